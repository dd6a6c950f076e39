"""bench/run.py: `corsair bench`'s options, refused out of range (the measurements have their
own tests: test_latency, test_http_timing, test_inprocess, test_memory, test_report)."""

import pytest

from bench.run import main


@pytest.mark.parametrize(
    "argv",
    [
        ["--load-requests", "0"],
        ["--encode-repeats", "0"],
        ["--load-clients", "0", "2"],
        ["--memory-models", "1000"],
        ["--memory-models", "200", "200"],
        ["--memory-models", "-1", "200"],
    ],
)
def test_main_refuses_options_out_of_range(argv, small_index):
    with pytest.raises(SystemExit) as exc:
        main(["--index", str(small_index), *argv])
    assert exc.value.code == 2
