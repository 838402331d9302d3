"""Names and fixed numbers of the Lite3 model (one place for every string the env looks up)."""

from __future__ import annotations

from pathlib import Path

XML_PATH: Path = Path(__file__).parent / "xmls" / "lite3.xml"

LEGS: tuple[str, ...] = ("FL", "FR", "HL", "HR")
JOINTS_PER_LEG: tuple[str, ...] = ("HipX", "HipY", "Knee")
# Actuator / joint order used for actions, q and dq everywhere: FL, FR, HL, HR x HipX, HipY, Knee.
JOINT_NAMES: tuple[str, ...] = tuple(f"{leg}_{j}" for leg in LEGS for j in JOINTS_PER_LEG)
NUM_JOINTS: int = len(JOINT_NAMES)

ROOT_BODY: str = "TORSO"
TERRAIN_GEOM: str = "terrain"
TERRAIN_HFIELD: str = "terrain"
CAMERA_SITE: str = "camera"
IMU_SITE: str = "imu"
FOOT_SITES: tuple[str, ...] = tuple(f"{leg}_foot" for leg in LEGS)
FOOT_GEOMS: tuple[str, ...] = tuple(f"{leg}_foot" for leg in LEGS)
TORSO_GEOMS: tuple[str, ...] = ("torso_col1", "torso_col2")
THIGH_GEOMS: tuple[str, ...] = tuple(f"{leg}_thigh_col" for leg in LEGS)
SHANK_GEOMS: tuple[str, ...] = tuple(f"{leg}_shank_col" for leg in LEGS)
# Thigh capsules reaching the knee (collision mode "legs"): the boxes above are mode "all"'s.
THIGH_CAPSULE_GEOMS: tuple[str, ...] = tuple(f"{leg}_thigh_cap" for leg in LEGS)
THIGH_BODIES: tuple[str, ...] = tuple(f"{leg}_THIGH" for leg in LEGS)
SHANK_BODIES: tuple[str, ...] = tuple(f"{leg}_SHANK" for leg in LEGS)

FOOT_RADIUS: float = 0.022
# Effort limits (N m) in JOINT_NAMES order: 24 hips, 36 knees.
TORQUE_LIMITS: tuple[float, ...] = (24.0, 24.0, 36.0) * 4
# Default standing pose (Isaac Lab Lite3 setup): HipX 0, HipY -0.65, Knee 1.3 rad.
DEFAULT_POSE: tuple[float, ...] = (0.0, -0.65, 1.3) * 4
# Base height of DEFAULT_POSE with the feet touching flat ground (kinematics of the MJCF).
NOMINAL_BASE_HEIGHT: float = 0.3485
# Base height at rest on flat ground under the default PD gains (Kp 60, Kd 2) with the default pose
# as targets: the legs give ~1.5 cm under the 11.9 kg body (measured; tests/test_env.py checks it).
STANDING_BASE_HEIGHT: float = 0.333

# Collision boxes (half sizes, centre in the body frame) used for the geometric torso and thigh
# terrain checks; kept equal to the MJCF's body_col geoms (a test checks it).
TORSO_BOXES: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    ((0.25, 0.05, 0.06), (0.0, 0.0, 0.01)),
    ((0.125, 0.1, 0.06), (0.0, 0.0, 0.01)),
)
THIGH_BOX: tuple[tuple[float, float, float], tuple[float, float, float]] = (
    (0.02, 0.0225, 0.1),
    (-0.015, 0.0, -0.08),
)
