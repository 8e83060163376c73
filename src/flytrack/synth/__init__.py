"""Synthetic recordings with known ground truth: random take-offs or a given motion, through
a random or a given rig, drawn as a fly that is not the tracker's model (or as the model).

One module per piece: :mod:`._trajectory` (scenarios), :mod:`._motion` (a given motion
table), :mod:`._fly` (the flies drawn), :mod:`._images` (image formation) and
:mod:`._recording` (the recording on disk).
"""

from ..io import POSE_COLUMNS, write_table
from ._fly import FLIES, ModelFly, UnlikeFly, draw_unlike_fly
from ._images import LABEL_BITS
from ._motion import MotionTable, read_motion
from ._recording import SynthConfig, make_rig, nominal_shape, synthesize
from ._trajectory import (
    SCENARIOS,
    Trajectory,
    folded_wing_quaternion,
    make_trajectory,
    random_proportions,
    random_start_orientation,
    stroke_frequency,
)

__all__ = [
    "FLIES", "LABEL_BITS", "POSE_COLUMNS", "SCENARIOS", "ModelFly", "MotionTable", "SynthConfig",
    "Trajectory", "UnlikeFly", "draw_unlike_fly", "folded_wing_quaternion", "make_rig",
    "make_trajectory", "nominal_shape", "random_proportions", "random_start_orientation",
    "read_motion", "stroke_frequency", "synthesize", "write_table",
]
