"""What a registration is asked: the engine's parameters (fixed for a service) and each call's
options."""

from dataclasses import dataclass, field

import numpy as np

from service.registration.ransac import RansacParams


@dataclass(frozen=True)
class EngineParams:
    k: int = 5  # nn_K: CAD neighbours per query point
    use_symmetry: bool = True
    symmetry_seeds: int = 32  # Algorithm 1's n
    symmetry_neighbours: int = 16  # feature-space neighbours clustered per seed
    ransac: RansacParams = field(default_factory=lambda: RansacParams(distance=0.045))
    screen_iterations: int = 250  # RANSAC budget per set in the screening round
    finalists: int = 3  # sets that go on to the full RANSAC budget
    icp_iterations: int = 20  # 0 turns the ICP polish off
    icp_distance: float = 0.06  # input units
    verify_poses: int = 4  # RANSAC hypotheses (over all sets and models) checked on the geometry
    verify_points: int = 256  # query points of the coarse geometric score and the short ICP
    verify_icp_iterations: int = 10  # the short ICP of each verified pose (when refining)
    field_cell: float = 0.03  # distance-field grid step, input units (about one voxel)
    principal_axes: bool = True  # verify the 24 principal-axes poses too (with `up`: yaws)
    up_yaws: int = 12  # with `up`: that many evenly spaced yaws instead (0 = none)
    principal_axes_sweep: int = 1  # > 1: also those poses turned by 90/sweep deg steps
    other_poses: int = 2  # distinct runner-up poses of each model returned beside its best


@dataclass(frozen=True)
class RegisterOptions:
    """Per-call choices; everything else comes from EngineParams."""

    seed: int = 0
    refine: bool = True  # ICP polish (kept only when it lowers the SCD)
    up: np.ndarray | None = None  # (3,) unit gravity-up in the query frame: yaw-only search
    deadline: float | None = None  # time.perf_counter() value past which RANSAC stops
