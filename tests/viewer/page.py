"""The page as the tests see it: one tab, its text by data-testid, the canvas's pixels by
colour, its console's errors; and the wire form of clouds."""

import base64
import io
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]

# A function, not an expression: the page's CSP (script-src 'self') forbids the eval that
# Playwright would poll an expression with.
IDLE = "() => !!window.corsairViewer && window.corsairViewer.ready && !window.corsairViewer.busy"
READY = "() => !!window.corsairViewer && window.corsairViewer.ready"
WAIT_MS = 60_000  # a registration on 2 slow cores, with room to spare
COLOUR_TOLERANCE = 12  # per channel: the sRGB round trip of a layer's colour moves it by 1-2


class Viewer:
    """One tab of the page, and what the tests read off it: text by data-testid, the canvas's
    pixels by colour, and the console's errors."""

    def __init__(self, page, base_url: str) -> None:
        self.page, self.base_url = page, base_url
        self.console_errors: list[str] = []
        self.page_errors: list[str] = []
        self.requested: list[str] = []
        self.ready_s = 0.0  # seconds from navigation to ready, of the last open()
        page.set_default_timeout(WAIT_MS)
        page.on("console", lambda m: m.type == "error" and self.console_errors.append(m.text))
        page.on("pageerror", lambda e: self.page_errors.append(str(e)))
        page.on("request", lambda r: self.requested.append(r.url))

    def open(self, path: str = "/viewer/") -> float:
        """Load the page; seconds from the navigation to the page's `ready`."""
        start = time.perf_counter()
        self.page.goto(self.base_url + path)
        self.page.wait_for_function(READY)
        return time.perf_counter() - start

    def wait_idle(self) -> None:
        self.page.wait_for_function(IDLE, timeout=WAIT_MS)

    def by(self, testid: str):
        return self.page.get_by_test_id(testid)

    def click(self, testid: str) -> None:
        """Click and wait for whatever the click started to finish."""
        self.by(testid).click()
        self.wait_idle()

    def text(self, testid: str) -> str:
        return self.by(testid).inner_text().strip()

    def upload(self, path: Path) -> None:
        self.by("file-input").set_input_files(str(path))
        self.wait_idle()

    def error(self) -> str | None:
        """The banner's message, None when the banner is hidden."""
        return self.text("error") if self.by("error-banner").is_visible() else None

    def colour(self, row_testid: str) -> tuple[int, int, int]:
        """The colour of a layer, from the swatch of its row in the lists beside the view."""
        swatch = self.by(row_testid).locator("[data-color]")
        return hex_rgb(swatch.get_attribute("data-color"))

    def canvas_rgb(self) -> np.ndarray:
        """The canvas as shown, (H, W, 3) int16."""
        from PIL import Image

        png = self.by("canvas").screenshot()
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)

    def pixels(self, **colours: tuple[int, int, int]) -> dict[str, int]:
        """Pixels of the canvas by colour: for each name, those nearest to its colour (within
        COLOUR_TOLERANCE); "other" counts the rest that are not the background."""
        background = hex_rgb(self.by("canvas").get_attribute("data-background"))
        rgb = self.canvas_rgb().reshape(-1, 3)
        rgb = rgb[np.abs(rgb - background).max(axis=1) > COLOUR_TOLERANCE]
        names = list(colours)
        if not names:
            return {"other": len(rgb)}
        ref = np.array([colours[n] for n in names], dtype=np.int16)
        dist = np.abs(rgb[:, None, :] - ref[None, :, :]).max(axis=2)
        nearest, close = dist.argmin(axis=1), dist.min(axis=1) <= COLOUR_TOLERANCE
        counts = {n: int(((nearest == i) & close).sum()) for i, n in enumerate(names)}
        return counts | {"other": int((~close).sum())}


def hex_rgb(value: str | None) -> tuple[int, int, int]:
    if not value or not value.startswith("#") or len(value) != 7:
        raise AssertionError(f"not a #rrggbb colour: {value!r}")
    return tuple(int(value[i : i + 2], 16) for i in (1, 3, 5))  # type: ignore[return-value]


def decode(wire: dict) -> np.ndarray:
    """xyz (N, 3) float32 of the base64 wire form."""
    raw = base64.b64decode(wire["data"])
    return np.frombuffer(raw, dtype="<f4" if wire["dtype"] == "float32" else "<f8").reshape(-1, 3)
