"""A file chosen in the page is decoded once by the service (POST /points/decode); what it
decoded is what the page shows and what it registers."""

import numpy as np
import pytest

from tests.viewer.page import decode

CAD_ID, CATEGORY = "demo-chair-0002", "chair"


def posed_model(api, seed: int = 7) -> np.ndarray:
    """A catalog model's stored points, xyz (N, 3), under a random pose."""
    wire = api.get(f"/models/{CAD_ID}/points", params={"category": CATEGORY}).json()["points"]
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.diag(r))
    R[:, 0] *= np.sign(np.linalg.det(R))  # a rotation, not a reflection
    return decode(wire).astype(np.float64) @ R.T + rng.uniform(-0.5, 0.5, 3)


def write_ascii_ply(path, xyz: np.ndarray) -> None:
    header = f"ply\nformat ascii 1.0\nelement vertex {len(xyz)}\n"
    header += "property float x\nproperty float y\nproperty float z\nend_header\n"
    path.write_text(header + "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in xyz))


@pytest.mark.parametrize("suffix", [".npy", ".ply"])
def test_an_uploaded_file_is_registered_as_the_service_decoded_it(viewer, api, tmp_path, suffix):
    xyz = posed_model(api)
    path = tmp_path / f"scan{suffix}"
    if suffix == ".npy":
        np.save(path, xyz.astype(np.float32))
    else:
        write_ascii_ply(path, xyz)
    viewer.upload(path)
    assert viewer.error() is None
    decoded = api.post("/points/decode", files={"file": (path.name, path.read_bytes())}).json()
    assert decoded["n_points"] == len(xyz)
    assert viewer.text("n-points") == str(decoded["n_points"])
    assert path.name in viewer.text("query-info")
    assert viewer.pixels(query=viewer.colour("layer-query-row"))["query"] > 300
    viewer.click("register")
    assert viewer.error() is None
    body = {"points": decoded["points"], "top_k": 3, "seed": 0, "refine": True}
    answer = api.post("/register", json=body).json()
    assert viewer.text("status") == answer["status"]
    assert viewer.text("cad-id") == answer["cad_id"]
    assert viewer.text("scd") == f"{answer['scd']:.5f}"  # scd.toFixed(5): see test_register.py
    assert viewer.by("gt-error").is_hidden()  # no true pose is known for a file


def test_a_file_dropped_on_the_zone_is_loaded(viewer, api):
    xyz = posed_model(api, seed=8)
    text = "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in xyz)
    # A drop as a browser makes it: a DataTransfer holding the file, built in the page.
    transfer = viewer.page.evaluate_handle(
        """(text) => {
            const transfer = new DataTransfer();
            transfer.items.add(new File([text], "dropped.xyz", { type: "text/plain" }));
            return transfer;
        }""",
        text,
    )
    viewer.by("drop-zone").dispatch_event("drop", {"dataTransfer": transfer})
    viewer.wait_idle()
    assert viewer.error() is None
    assert viewer.text("n-points") == str(len(xyz))
    assert "dropped.xyz" in viewer.text("query-info")
