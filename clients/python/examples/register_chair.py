"""Register a chair with a running corsair server and print its pose.

    make run                                              # another shell: the demo server
    .venv/bin/python clients/python/examples/register_chair.py
    .venv/bin/python clients/python/examples/register_chair.py scan.npy --url http://robot:8000

With a .npy (an N x 3 array) it registers that. Without one it generates chair 7 of the demo
catalog with the repository's procedural generator, `model.shapes` (numpy only; the one import
from outside the SDK, so that mode runs from a checkout of the repository), resamples it and
poses it at random, then compares the pose the server found with the true one.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

from corsair_client import CorsairClient

REPO = Path(__file__).resolve().parents[3]


def generated_chair(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """xyz (N, 3) of demo chair `seed`, posed: xyz ≈ rot @ cad_point + trans."""
    sys.path.insert(0, str(REPO))
    from model.shapes import generate

    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    rot = q * np.sign(np.diag(r))  # a uniformly random rotation...
    rot *= np.linalg.det(rot)  # ...with det +1
    trans = rng.uniform(-0.5, 0.5, size=3)
    xyz = generate("chair", seed).sample(5000, seed=seed + 1000) @ rot.T + trans
    return xyz, rot, trans


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scan", nargs="?", type=Path, help="an (N, 3) .npy; default: generated")
    parser.add_argument("--url", default=None, help="default: CORSAIR_BASE_URL or localhost")
    parser.add_argument("--seed", type=int, default=7, help="the generated chair")
    args = parser.parse_args()

    truth = None
    if args.scan is not None:
        xyz = np.load(args.scan)
    else:
        xyz, *truth = generated_chair(args.seed)

    with CorsairClient(base_url=args.url) as corsair:
        pose = corsair.register(xyz, "chair", seed=0)

    np.set_printoptions(precision=4, suppress=True)
    print(f"cad_id {pose.cad_id}, status {pose.status.value} {pose.reason}".rstrip())
    if not pose.found:
        return
    print(f"query ≈ R @ cad_point + p, SCD {pose.scd:.4f} (query units)")
    print(f"R =\n{pose.R}\np = {pose.p}")
    if truth is not None:
        rot, trans = truth
        cos = (np.trace(rot.T @ pose.R) - 1) / 2
        angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        print(f"vs. the true pose: {angle:.2f} degrees, {np.linalg.norm(pose.p - trans):.4f} apart")


if __name__ == "__main__":
    main()
