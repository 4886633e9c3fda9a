"""Body dimensions of the operator: anthropometric defaults scaled by height, plus a margin.

Segment lengths are the Drillis & Contini ratios of standing height H (as reproduced in Winter,
*Biomechanics and Motor Control of Human Movement*, Fig. 4.1): upper arm 0.186 H, forearm 0.146 H,
hand 0.108 H, shoulder breadth 0.259 H (outer, across the deltoids), hip breadth 0.191 H. Every
other figure is given at the reference height ``H_REF`` = 1.75 m and scaled isometrically by
H / H_REF (radii included). ``margin`` is added to every radius when shapes are built (it absorbs
calibration and tracking error and the sensing tolerance Z_d of the separation distance).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from server.avatar import _checks as chk
from server.avatar.errors import InvalidInput

H_REF = 1.75  # m, the reference standing height of the defaults
MARGIN = 0.05  # m, default safety margin on every radius

# Drillis & Contini segment ratios (fractions of standing height)
UPPER_ARM_RATIO = 0.186
FOREARM_RATIO = 0.146
HAND_RATIO = 0.108
SHOULDER_BREADTH_RATIO = 0.259
HIP_BREADTH_RATIO = 0.191
# shoulder height 0.818 H minus hip (greater trochanter) height 0.530 H, same figure
TORSO_RATIO = 0.818 - 0.530

# radii at H_REF (m): mid-upper-arm circumference 34.2 cm (NHANES 2007-2010 mean, men) / 2 pi;
# forearm 4.5 cm (the upper end of 4-4.5 cm, from 25-28 cm circumferences); an estimated hand
# (no joints tracked) 5 cm, about half a hand breadth with the thumb (not from a survey)
UPPER_ARM_RADIUS_REF = 0.342 / (2.0 * 3.141592653589793)
FOREARM_RADIUS_REF = 0.045
HAND_RADIUS_REF = 0.05

# the neck and the shoulder centre from the head (VRArmIK, Parger et al. VRST 2018): neck = head +
# R_head (0, -1, back 0.05) 0.03 m; shoulder centre = neck + (0, -0.10, back 0.02) m in the chest
# frame. The spec marks these as figures to tune (the anatomical neck pivot is lower).
NECK_DOWN_REF = 0.03
NECK_BACK_REF = 0.05 * 0.03
SHOULDER_DROP_REF = 0.10
SHOULDER_BACK_REF = 0.02

# the head sphere: chin to crown is about 0.13 H (0.23 m), so a 0.115 m radius centred at eye
# height, 0.06 m behind the eyes, spans chin to crown and the back of the head to the visor
HEAD_RADIUS_REF = 0.115
HEAD_BACK_REF = 0.06


@dataclass(frozen=True)
class BodyDimensions:
    """Lengths and radii of the avatar in metres (radii without the margin).

    Build with ``BodyDimensions.for_height(h, margin)``; ``with_wrist_span`` replaces the arm
    lengths with ones measured in a T-pose.
    """

    height: float
    margin: float
    upper_arm: float  # shoulder joint -> elbow
    forearm: float  # elbow -> wrist
    hand: float  # wrist -> fingertip
    shoulder_breadth: float  # outer breadth across the deltoids
    shoulder_width: float  # between the shoulder joint centres
    hip_width: float
    torso_length: float  # shoulder centre -> hip centre
    neck_down: float  # head -> neck, in the head frame
    neck_back: float
    shoulder_drop: float  # neck -> shoulder centre, in the chest frame
    shoulder_back: float
    head_radius: float
    head_back: float  # head sphere centre behind the eyes, in the head frame
    upper_arm_radius: float
    forearm_radius: float
    hand_radius: float  # for a hand whose joints are not tracked
    torso_radius: float

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in ("margin", "neck_down", "neck_back", "shoulder_drop", "shoulder_back"):
                chk.non_negative(value, f.name)
            elif f.name != "head_back":
                chk.positive(value, f.name)
            else:
                chk.finite(value, f.name)
            object.__setattr__(self, f.name, float(value))
        if not 0.5 <= self.height <= 2.5:
            raise InvalidInput(f"height {self.height} m is not a human height (0.5-2.5 m)")
        if self.margin > 0.5:
            raise InvalidInput(f"margin {self.margin} m is above 0.5 m", margin=self.margin)
        if self.shoulder_width >= self.shoulder_breadth:
            raise InvalidInput(
                f"shoulder joint width {self.shoulder_width:.3f} m must be below the outer "
                f"breadth {self.shoulder_breadth:.3f} m",
                shoulder_width=self.shoulder_width,
                shoulder_breadth=self.shoulder_breadth,
            )

    @classmethod
    def for_height(cls, height: float = H_REF, margin: float = MARGIN) -> BodyDimensions:
        """The defaults for an operator of standing ``height`` (m) with ``margin`` (m)."""
        h = chk.positive(height, "height")
        s = h / H_REF
        upper_r = UPPER_ARM_RADIUS_REF * s
        breadth = SHOULDER_BREADTH_RATIO * h
        hip = HIP_BREADTH_RATIO * h
        return cls(
            height=h,
            margin=chk.non_negative(margin, "margin"),
            upper_arm=UPPER_ARM_RATIO * h,
            forearm=FOREARM_RATIO * h,
            hand=HAND_RATIO * h,
            shoulder_breadth=breadth,
            # the outer breadth is measured over the deltoids, the upper arms' outline
            shoulder_width=breadth - 2.0 * upper_r,
            hip_width=hip,
            torso_length=TORSO_RATIO * h,
            neck_down=NECK_DOWN_REF * s,
            neck_back=NECK_BACK_REF * s,
            shoulder_drop=SHOULDER_DROP_REF * s,
            shoulder_back=SHOULDER_BACK_REF * s,
            head_radius=HEAD_RADIUS_REF * s,
            head_back=HEAD_BACK_REF * s,
            upper_arm_radius=upper_r,
            forearm_radius=FOREARM_RADIUS_REF * s,
            hand_radius=HAND_RADIUS_REF * s,
            torso_radius=hip / 2.0,  # the hip breadth bounds the trunk's breadth
        )

    def with_wrist_span(self, span: float) -> BodyDimensions:
        """Arm lengths from a T-pose wrist-to-wrist ``span`` (m): upper arm + forearm =
        (span - shoulder_width) / 2, split in the Drillis & Contini ratio 0.186 : 0.146."""
        s = chk.positive(span, "span")
        arm = (s - self.shoulder_width) / 2.0
        if arm <= 0.2 * self.height or arm >= 0.6 * self.height:
            raise InvalidInput(
                f"a wrist span of {s:.3f} m gives arms of {arm:.3f} m for a height of "
                f"{self.height:.2f} m (expected 0.2-0.6 of the height)",
                span=s,
                arm=arm,
            )
        upper = arm * UPPER_ARM_RATIO / (UPPER_ARM_RATIO + FOREARM_RATIO)
        return dataclasses.replace(self, upper_arm=upper, forearm=arm - upper)

    @property
    def arm_length(self) -> float:
        """Shoulder joint to wrist with the arm straight."""
        return self.upper_arm + self.forearm

    @property
    def reach(self) -> float:
        """Shoulder joint to fingertip with the arm straight."""
        return self.upper_arm + self.forearm + self.hand

    @property
    def arm_span(self) -> float:
        """Fingertip to fingertip in a T-pose."""
        return self.shoulder_width + 2.0 * self.reach
