"""Names shared by the whole pipeline: segments, joints, contact pairs, parameters.

Every name a user sees is the thesis's (Wu 2022, Tables 2-1, 2-4, 2-5).
Right is -y (x forward, y left, z up), as in Madymo's occupant convention.
"""

from __future__ import annotations

# --- Segments (Sec 2.4; Table 2-2). MuJoCo body names. ----------------------
SEGMENTS: tuple[str, ...] = (
    "pelvis", "virtual_waist", "lower_torso", "upper_torso", "head",
    "thigh_r", "thigh_l", "leg_r", "leg_l", "foot_r", "foot_l",
)

# Segments whose motion is analysed (Sec 3.1). "trunk" is the upper torso.
RESPONSE_SEGMENTS: tuple[str, ...] = ("head", "trunk", "pelvis")
RESPONSE_BODY: dict[str, str] = {"head": "head", "trunk": "upper_torso", "pelvis": "pelvis"}
DOFS: tuple[str, ...] = ("x", "y", "z", "roll", "pitch", "yaw")
MOTIONS: tuple[str, ...] = ("fore_aft", "lateral", "vertical")
MOTION_AXIS: dict[str, int] = {"fore_aft": 0, "lateral": 1, "vertical": 2}


def motion_axis_letter(motion: str) -> str:
    """The platform axis a seat motion shakes: "x" (fore_aft), "y" (lateral), "z" (vertical)."""
    if motion not in MOTION_AXIS:
        raise ValueError(f"unknown motion {motion!r} (known: {', '.join(MOTIONS)})")
    return "xyz"[MOTION_AXIS[motion]]


# Simulation backends (`simulation.backend`): auto picks; mjx: batched MJX; fused: this model's
# dynamics as one GPU kernel per batch (simulate/engines/fused.py); mujoco: the MuJoCo C engine;
# native: the fused step compiled to C, rows over CPU threads (simulate/engines/native.py).
BACKENDS: tuple[str, ...] = ("auto", "mjx", "fused", "mujoco", "native")

# Table 3-1: gains required by each seat motion's criterion, in the order of
# the thesis's error index n (n=1 x/fore-aft, 2 y/lateral, 3 z/vertical,
# 4 roll/lateral, 5 pitch/fore-aft, 6 yaw/lateral).
REQUIRED_DOFS: dict[str, tuple[str, ...]] = {
    "fore_aft": ("x", "pitch"),
    "lateral": ("y", "roll", "yaw"),
    "vertical": ("z",),
}

# --- Joints (Table 2-1). Spherical joints are three hinges (Cardan restraint:
# x, then y, then z, in the child's frame); MuJoCo joint names below. --------
JOINTS: dict[str, tuple[str, ...]] = {
    "J11 waist translation": ("waist_tz",),                      # slide, virtual_waist
    "J12 waist": ("waist_rx", "waist_ry", "waist_rz"),            # lower_torso
    "J3 back spine": ("spine_rx", "spine_ry", "spine_rz"),        # upper_torso
    "J4 right hip": ("hip_r_rx", "hip_r_ry", "hip_r_rz"),         # thigh_r
    "J5 left hip": ("hip_l_rx", "hip_l_ry", "hip_l_rz"),          # thigh_l
    "J6 right knee": ("knee_r_ry",),                              # leg_r
    "J7 left knee": ("knee_l_ry",),                               # leg_l
    "J8 neck": ("neck_rx", "neck_ry", "neck_rz"),                 # head
    "J9 right ankle": ("ankle_r_ry",),                            # foot_r
    "J10 left ankle": ("ankle_l_ry",),                            # foot_l
}
FREE_JOINT = "pelvis_free"

# --- Parameters (Table 2-4), in the table's order. ---------------------------
PARAM_NAMES: tuple[str, ...] = (
    "Swx", "Dwx", "Swy", "Dwy", "Swz", "Dwz",
    "Strx", "Dtrx", "Stry", "Dtry", "Strz", "Dtrz",
    "Shx", "Dhx", "Shy", "Dhy", "Shz", "Dhz",
    "Snx", "Dnx", "Sny", "Dny", "Snz", "Dnz",
    "Swt", "Dwt", "Sp", "Ds", "Sto", "Dsb", "Sth", "Dss",
)
PARAM_INDEX: dict[str, int] = {n: i for i, n in enumerate(PARAM_NAMES)}

# What each joint parameter drives: stiffness -> jnt_stiffness, damping ->
# dof_damping of these joints (hips symmetric: one value for left and right).
JOINT_PARAMS: dict[str, tuple[str, ...]] = {
    "Swx": ("waist_rx",), "Dwx": ("waist_rx",),
    "Swy": ("waist_ry",), "Dwy": ("waist_ry",),
    "Swz": ("waist_rz",), "Dwz": ("waist_rz",),
    "Strx": ("spine_rx",), "Dtrx": ("spine_rx",),
    "Stry": ("spine_ry",), "Dtry": ("spine_ry",),
    "Strz": ("spine_rz",), "Dtrz": ("spine_rz",),
    "Shx": ("hip_r_rx", "hip_l_rx"), "Dhx": ("hip_r_rx", "hip_l_rx"),
    "Shy": ("hip_r_ry", "hip_l_ry"), "Dhy": ("hip_r_ry", "hip_l_ry"),
    "Shz": ("hip_r_rz", "hip_l_rz"), "Dhz": ("hip_r_rz", "hip_l_rz"),
    "Snx": ("neck_rx",), "Dnx": ("neck_rx",),
    "Sny": ("neck_ry",), "Dny": ("neck_ry",),
    "Snz": ("neck_rz",), "Dnz": ("neck_rz",),
    "Swt": ("waist_tz",), "Dwt": ("waist_tz",),
}

# --- Left-right symmetry. -------------------------------------------------------------------
# The body and the seat are mirror images about the x-z plane (one value per hip pair, the
# same anthropometry left and right), and the body settles symmetric. Fore-aft and vertical
# seat motion lie in that plane, so they leave every antisymmetric coordinate at rest: the
# roll and yaw of the midline joints (waist, spine, neck), whose springs and dampers then do
# no work. Measured: doubling any of those 12 parameters changes the fore-aft and vertical
# gains by <= 2e-14 of their size with the native step, <= 3e-10 with MuJoCo C, whose sums
# are not exact mirror images (round-off; tests/test_symmetry.py). The hips' roll and
# yaw are not among them: the two thighs move as mirror images, not at rest, and Shx, Dhx,
# Shz, Dhz move those gains by ~2e-4. The fit's Jacobian uses this (`search.levenberg.Blocks`).
SYMMETRIC_MOTIONS: tuple[str, ...] = ("fore_aft", "vertical")
ANTISYMMETRIC_PARAMS: tuple[str, ...] = tuple(
    p for p, joints in JOINT_PARAMS.items()
    if all(not j.endswith(("_r_rx", "_l_rx", "_r_rz", "_l_rz")) and j.endswith(("_rx", "_rz"))
           for j in joints))

# --- Contacts (Sec 2.6) between body segments and platform surfaces. --------
# (pair name, body segment, platform surface, stiffness param, damping param).
# None for a parameter means the fixed Table 2-5 value (feet-floor).
# MJCF names of the platform surfaces (box geoms of the mocap body "platform").
SURFACES: tuple[str, ...] = ("seat_pan", "backrest_lower", "backrest_upper", "floor")
CONTACT_PAIRS: tuple[tuple[str, str, str, str | None, str | None], ...] = (
    ("C1", "pelvis", "seat_pan", "Sp", "Ds"),
    ("C2_lower", "lower_torso", "backrest_lower", "Sto", "Dsb"),
    ("C2_upper", "upper_torso", "backrest_upper", "Sto", "Dsb"),
    ("C3", "thigh_r", "seat_pan", "Sth", "Dss"),
    ("C4", "thigh_l", "seat_pan", "Sth", "Dss"),
    ("C5_r", "foot_r", "floor", None, None),
    ("C5_l", "foot_l", "floor", None, None),
)
