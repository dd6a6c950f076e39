# Two commands do everything on a fresh machine: `make run` and `make test`.
# Each first runs `make setup` (a stamp file, so it is done once per pyproject change).
# Set-up includes the `train` extra (torch==2.13.0, CPU build here) so the torch/ONNX parity tests run.
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.setup-stamp
DEMO_INDEX := .cache/demo-index
SYSTEM_LIBS := libusb-1.0-0 libgl1 libegl1 libgomp1
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: setup run test lint bench eval drill demo-index clean

setup: $(STAMP)

# Open3D needs a few system libraries; install them when we are root and they are missing.
$(STAMP): pyproject.toml clients/python/pyproject.toml bench/pyproject.toml
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && ! dpkg -s $(SYSTEM_LIBS) >/dev/null 2>&1; then apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $(SYSTEM_LIBS); fi
	test -x $(BIN)/python || python3 -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev,train]'
	$(BIN)/pip install -q -e clients/python
	$(BIN)/pip install -q -e bench
	touch $@

# The embedded default catalog: generated chairs and tables, built once and cached; rebuilt when
# a shipped per-category model changes (it encodes that category).
$(DEMO_INDEX)/manifest.json: $(STAMP) $(wildcard model/shapes/*.py model/demo.py service/features/*.py model/artifacts/*.onnx)
	$(BIN)/corsair index demo --out $(DEMO_INDEX)

demo-index: $(DEMO_INDEX)/manifest.json

run: $(DEMO_INDEX)/manifest.json
	$(BIN)/corsair serve --index $(DEMO_INDEX) --host $(HOST) --port $(PORT)

test: $(STAMP)
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check . && $(BIN)/mypy

bench: $(DEMO_INDEX)/manifest.json
	$(BIN)/corsair bench --index $(DEMO_INDEX)

# Tables I-III of the paper on held-out shapes (ShapeNet when ../shared has it): .cache/eval/report.md
eval: $(STAMP)
	$(BIN)/corsair eval --draws 3 --out .cache/eval

# Reliability drills on loopback (load, soak, reload, SIGKILL, SIGTERM): docs/reliability.md
drill: $(STAMP)
	$(BIN)/corsair drill --requests 2000 --out docs/reliability.json --doc docs/reliability.md

clean:
	rm -rf $(VENV) .cache
