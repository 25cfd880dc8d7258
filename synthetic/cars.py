"""A procedural family of car meshes: sedans, hatchbacks, wagons, SUVs, vans and pickups.

The same family serves twice: the synthetic KITTI world ray-casts scenes of these cars, and the CAD
library that builds the PCA shape space draws its cars from it with other seeds. So every mesh is
closed and outward-oriented (a body and four wheels, five disjoint closed components), its bounds
are exactly the labelled box, and the shape varies continuously with the parameters (a fixed vertex
count per class).

Object frame: origin at the bottom centre of the box, x along the length with the front at +x, y
down (the car occupies y in [-height, 0]), z across. Internally the code works with ``d`` = distance
behind the front tip (x = length/2 - d) and ``u`` = height above the ground (y = -u).

Construction: the body is lofted from cross-sections at ~45 stations along the length. Each section
is a closed polygon in the (z, u) plane with a fixed number of points: a flat bottom at the ground
clearance, a wheel-well notch (raised to the arch under the wheel arches, collapsed elsewhere), the
sill, a slightly bulged body side up to the shoulder, then a top that is either a crowned panel
(hood, boot lid) or a greenhouse (glass inset from the shoulder and leaning inwards, rounded roof
rails, crowned roof), or for a pickup's bed a U (rail, inner wall, floor). Every section is a graph
over z on its upper and lower chain, which keeps the sections and their blends simple polygons. The
top of the sections follows a smoothed side silhouette (nose, hood, windshield, roof, rear window,
deck, tail). The tube is closed with concentric flat rings and a fan at both ends. Wheels are 24-sided
closed cylinders standing in the wheel wells with a gap all round, so they never touch the body.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import trimesh

from synthetic.materials import GLASS, LIGHT_FRONT, LIGHT_REAR, PAINT, TYRE

CAR_CLASSES = ("sedan", "hatchback", "wagon", "suv", "van", "pickup")
# Rough KITTI-like mix: most cars are sedans and hatchbacks.
CLASS_FREQUENCIES = (0.34, 0.27, 0.14, 0.13, 0.07, 0.05)

# KITTI "Car" dimension statistics (metres) that every car stays within.
LENGTH_RANGE = (3.2, 5.5)
WIDTH_RANGE = (1.4, 2.0)
HEIGHT_RANGE = (1.3, 2.0)

# Fixed construction constants (metres unless noted). Kept out of CarParams because they are
# detail, not shape: varying them would not make the family more diverse in a useful way.
_HOOD_CROWN = 0.05  # height of the top panel over the shoulder where there is no greenhouse
_ARCH_GAP = 0.045  # radial gap between tyre and wheel arch
_ARCH_LEAD = 0.03  # the bottom ramps up to the arch's vertical sides over this run
_WELL_GAP = 0.03  # lateral gap between the tyre's inner face and the wheel well's inner wall
_LOW_IN = 0.03  # the sill is this far inside the widest line
_SIDE_IN = 0.045  # the shoulder is this far inside the widest line
_SILL_R = 0.04  # radius of the lower body edge
_SHOULDER_R = 0.06  # radius of the shoulder
_ROOF_R = 0.07  # radius of the roof rails
_LEDGE = 0.012  # rise of the window seal over the shoulder
_TIP_WIDTH = 0.8  # width of the front/rear face relative to the body (plan-view corner rounding)
_SMOOTH = 0.07  # half window of the box filter that rounds the side silhouette
_NOSE_LEN = 0.16  # run of the front edge from the nose to the hood
_FRONT_LIFT, _REAR_LIFT = 0.12, 0.15  # rise of the body bottom at the bumpers
_RAIL_W = 0.06  # pickup bed rail width
_FLOOR_R = 0.04  # pickup bed floor corner radius
_BED_WALL = 0.05  # pickup: cab back to bed front wall
_TAILGATE = 0.06  # pickup tailgate thickness
_CAP_SCALES = (0.7, 0.35)  # concentric rings closing the tube ends
_WHEEL_SEGMENTS = 24
_N_TOP = 10  # points of the top part of a half section
_N_HALF = 14 + _N_TOP  # points of a half section, bottom centre to top centre

# Index of the half-section point at which an edge ends -> what that edge is (for materials).
_E_GH_SIDE = range(15, 19)  # side glass (when the station has a greenhouse)
_E_PILLAR = 19  # roof rail / A-pillar
_E_ROOF = range(20, 24)  # roof: windshield or rear window where the silhouette slopes
_E_LAMP = (11, 12)  # top of the upper body side and the lower half of the shoulder


@dataclass(frozen=True)
class CarParams:
    """Parameters of one car. All fields are plain scalars (a flat Parquet row).

    Fractions of ``length`` are measured from the front tip backwards; fractions of ``height`` from
    the ground up. ``bed_length`` and ``bed_floor`` are used by pickups only and are 0 otherwise;
    a pickup's bed rail and tailgate follow the beltline, and its deck_height and tail_height are
    unused (the sampler sets them to the beltline).
    """

    car_class: str
    seed: int
    length: float  # m
    width: float  # m
    height: float  # m
    hood_length: float  # front tip -> windshield base, fraction of length
    windshield_angle: float  # degrees above horizontal
    roof_end: float  # front tip -> roof end (top of the rear window / cab back), fraction of length
    rear_window_angle: float  # degrees above horizontal
    nose_height: float  # top of the front face, fraction of height
    hood_height: float  # hood at the windshield base, fraction of height
    deck_height: float  # boot lid / deck at the rear-window base, fraction of height
    tail_height: float  # top of the rear face, fraction of height
    beltline: float  # beltline at the windshield base, fraction of height
    beltline_rise: float  # m the beltline rises from the windshield base to the tail
    ground_clearance: float  # m, body bottom above the ground
    wheel_radius: float  # m
    front_overhang: float  # front tip -> front axle, fraction of length
    wheelbase: float  # fraction of length
    track_inset: float  # m from the body side (half width) to the tyre's outer face
    tyre_width: float  # m
    nose_radius: float  # m, plan-view rounding of the front corners (length it takes)
    tail_radius: float  # m, the same at the rear
    tumblehome: float  # inward lean of the side glass, dz/du
    shoulder_inset: float  # m the glass sits inside the shoulder
    roof_arch: float  # m the roof centre rises over its front/rear ends (side view)
    roof_crown: float  # m the roof centre rises over its rails (cross-section)
    bed_length: float = 0.0  # pickup: inner bed length, fraction of length
    bed_floor: float = 0.0  # pickup: bed floor height, fraction of height

    def __post_init__(self) -> None:
        if self.car_class not in CAR_CLASSES:
            raise ValueError(f"car_class must be one of {CAR_CLASSES}, got {self.car_class!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise ValueError(f"seed must be an int, got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))
        for f in dataclasses.fields(self):
            if f.name in ("car_class", "seed"):
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"{f.name} must be a number, got {value!r}")
            value = float(value)  # numpy scalars -> plain floats, so asdict() is a flat row
            object.__setattr__(self, f.name, value)
            lo, hi = _FIELD_RANGES[f.name]
            if not (lo <= value <= hi):  # also rejects NaN
                raise ValueError(f"{f.name} = {value} outside [{lo}, {hi}]")
        if self.car_class == "pickup":
            if self.bed_length < 0.2 or self.bed_floor < 0.3:
                raise ValueError("bed_length >= 0.2 and bed_floor >= 0.3 required for a pickup")
        elif self.bed_length != 0.0 or self.bed_floor != 0.0:
            raise ValueError(f"bed_length and bed_floor must be 0 for a {self.car_class}")
        _Layout(self)  # cross-field consistency; raises ValueError naming the field


# Validity ranges of the fields (wider than any class distribution; dimensions are KITTI's).
_FIELD_RANGES: dict[str, tuple[float, float]] = {
    "length": LENGTH_RANGE, "width": WIDTH_RANGE, "height": HEIGHT_RANGE,
    "hood_length": (0.08, 0.4), "windshield_angle": (15.0, 70.0), "roof_end": (0.4, 0.98),
    "rear_window_angle": (15.0, 89.0), "nose_height": (0.3, 0.7), "hood_height": (0.4, 0.8),
    "deck_height": (0.4, 0.85), "tail_height": (0.3, 0.8), "beltline": (0.45, 0.8),
    "beltline_rise": (0.0, 0.15), "ground_clearance": (0.08, 0.3), "wheel_radius": (0.25, 0.45),
    "front_overhang": (0.12, 0.28), "wheelbase": (0.5, 0.72), "track_inset": (0.0, 0.12),
    "tyre_width": (0.14, 0.3), "nose_radius": (0.05, 0.45), "tail_radius": (0.05, 0.45),
    "tumblehome": (0.0, 0.6), "shoulder_inset": (0.0, 0.08), "roof_arch": (0.0, 0.1),
    "roof_crown": (0.0, 0.08), "bed_length": (0.0, 0.45), "bed_floor": (0.0, 0.7),
}

# Per-class distributions: each shape field uniform in its range (smooth variation within a class).
# deck_height (and for pickups tail_height, bed_length) are derived in the sampler instead.
_CLASS_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "sedan": dict(
        length=(4.3, 5.0), width=(1.70, 1.86), height=(1.38, 1.50), hood_length=(0.25, 0.29),
        windshield_angle=(24, 31), roof_end=(0.67, 0.72), rear_window_angle=(22, 30),
        nose_height=(0.47, 0.54), hood_height=(0.63, 0.67), tail_height=(0.60, 0.65),
        beltline=(0.67, 0.70), beltline_rise=(0.05, 0.08), ground_clearance=(0.13, 0.16),
        wheel_radius=(0.30, 0.335), front_overhang=(0.19, 0.215), wheelbase=(0.57, 0.61),
        track_inset=(0.02, 0.05), tyre_width=(0.19, 0.23), nose_radius=(0.18, 0.30),
        tail_radius=(0.15, 0.25), tumblehome=(0.22, 0.35), shoulder_inset=(0.02, 0.045),
        roof_arch=(0.02, 0.05), roof_crown=(0.02, 0.04)),
    "hatchback": dict(
        length=(3.6, 4.2), width=(1.64, 1.78), height=(1.42, 1.55), hood_length=(0.24, 0.29),
        windshield_angle=(26, 33), roof_end=(0.79, 0.84), rear_window_angle=(46, 62),
        nose_height=(0.46, 0.52), hood_height=(0.60, 0.64), tail_height=(0.56, 0.61),
        beltline=(0.63, 0.67), beltline_rise=(0.04, 0.08), ground_clearance=(0.13, 0.155),
        wheel_radius=(0.29, 0.315), front_overhang=(0.18, 0.21), wheelbase=(0.60, 0.64),
        track_inset=(0.02, 0.05), tyre_width=(0.175, 0.205), nose_radius=(0.15, 0.25),
        tail_radius=(0.10, 0.16), tumblehome=(0.20, 0.32), shoulder_inset=(0.02, 0.04),
        roof_arch=(0.01, 0.04), roof_crown=(0.02, 0.04)),
    "wagon": dict(
        length=(4.4, 5.0), width=(1.72, 1.86), height=(1.42, 1.55), hood_length=(0.22, 0.27),
        windshield_angle=(25, 32), roof_end=(0.87, 0.91), rear_window_angle=(55, 70),
        nose_height=(0.47, 0.53), hood_height=(0.62, 0.66), tail_height=(0.58, 0.64),
        beltline=(0.66, 0.69), beltline_rise=(0.04, 0.07), ground_clearance=(0.13, 0.16),
        wheel_radius=(0.305, 0.335), front_overhang=(0.18, 0.21), wheelbase=(0.57, 0.61),
        track_inset=(0.02, 0.05), tyre_width=(0.19, 0.23), nose_radius=(0.18, 0.30),
        tail_radius=(0.12, 0.20), tumblehome=(0.20, 0.32), shoulder_inset=(0.02, 0.045),
        roof_arch=(0.01, 0.035), roof_crown=(0.02, 0.04)),
    "suv": dict(
        length=(4.3, 5.0), width=(1.78, 1.95), height=(1.65, 1.90), hood_length=(0.22, 0.27),
        windshield_angle=(28, 36), roof_end=(0.88, 0.93), rear_window_angle=(62, 78),
        nose_height=(0.44, 0.50), hood_height=(0.58, 0.62), tail_height=(0.56, 0.61),
        beltline=(0.62, 0.65), beltline_rise=(0.03, 0.06), ground_clearance=(0.19, 0.23),
        wheel_radius=(0.34, 0.38), front_overhang=(0.18, 0.21), wheelbase=(0.57, 0.61),
        track_inset=(0.02, 0.05), tyre_width=(0.22, 0.26), nose_radius=(0.20, 0.32),
        tail_radius=(0.12, 0.22), tumblehome=(0.15, 0.26), shoulder_inset=(0.02, 0.04),
        roof_arch=(0.01, 0.03), roof_crown=(0.02, 0.04)),
    "van": dict(
        length=(4.6, 5.4), width=(1.80, 2.0), height=(1.80, 2.0), hood_length=(0.12, 0.16),
        windshield_angle=(34, 44), roof_end=(0.92, 0.95), rear_window_angle=(76, 86),
        nose_height=(0.38, 0.44), hood_height=(0.50, 0.54), tail_height=(0.50, 0.55),
        beltline=(0.54, 0.57), beltline_rise=(0.0, 0.04), ground_clearance=(0.15, 0.19),
        wheel_radius=(0.31, 0.35), front_overhang=(0.16, 0.19), wheelbase=(0.58, 0.63),
        track_inset=(0.02, 0.05), tyre_width=(0.20, 0.24), nose_radius=(0.20, 0.35),
        tail_radius=(0.10, 0.18), tumblehome=(0.08, 0.18), shoulder_inset=(0.015, 0.035),
        roof_arch=(0.0, 0.02), roof_crown=(0.02, 0.04)),
    "pickup": dict(
        length=(4.9, 5.5), width=(1.80, 2.0), height=(1.72, 1.95), hood_length=(0.22, 0.26),
        windshield_angle=(33, 40), roof_end=(0.60, 0.64), rear_window_angle=(78, 86),
        nose_height=(0.50, 0.56), hood_height=(0.59, 0.62), beltline=(0.62, 0.65),
        beltline_rise=(0.0, 0.03), ground_clearance=(0.21, 0.25), wheel_radius=(0.36, 0.39),
        front_overhang=(0.16, 0.19), wheelbase=(0.60, 0.64), track_inset=(0.02, 0.05),
        tyre_width=(0.24, 0.27), nose_radius=(0.15, 0.25), tail_radius=(0.06, 0.10),
        tumblehome=(0.12, 0.22), shoulder_inset=(0.02, 0.04), roof_arch=(0.0, 0.02),
        roof_crown=(0.02, 0.035), bed_floor=(0.50, 0.55)),
}


def _smoothstep(t: np.ndarray | float) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _smooth_pl(d: np.ndarray, xs: np.ndarray, ys: np.ndarray, half: float) -> np.ndarray:
    """Piecewise-linear function through (xs, ys), box-filtered over [d - half, d + half]."""
    offsets = np.linspace(-half, half, 9)
    return np.mean([np.interp(d + o, xs, ys) for o in offsets], axis=0)


class _Layout:
    """Everything derived from CarParams along the length: silhouette, stations, wheels.

    Constructing it checks the cross-field constraints (raising ValueError that names the field),
    so CarParams.__post_init__ uses it as the validator. ``margin`` (m) tightens the clearances; the
    sampler uses it so that rounding the dimensions afterwards keeps a car valid.
    """

    def __init__(self, p: CarParams, margin: float = 0.0) -> None:
        self.p = p
        l, w, h = p.length, p.width, p.height
        self.l, self.w, self.h = l, w, h
        self.pickup = p.car_class == "pickup"
        self.W0 = w / 2
        self.r = p.wheel_radius
        self.clr = p.ground_clearance
        self.B0 = p.beltline * h
        if self.clr > self.r - 0.08 - margin:
            raise ValueError("ground_clearance must be at least 0.08 m below wheel_radius")

        # Wheels, wells and arches.
        self.d_axle = np.array([p.front_overhang * l, (p.front_overhang + p.wheelbase) * l])
        self.R_arch = self.r + _ARCH_GAP
        # The arch is a half circle over the axle with vertical sides below the axle; the body
        # bottom starts rising to it _ARCH_LEAD ahead of and behind the arch.
        self.dx_arch = self.R_arch + _ARCH_LEAD
        self.u_ceil_max = self.r + self.R_arch
        self.z_out = self.W0 - p.track_inset
        self.z_in = self.z_out - p.tyre_width
        self.z_well = self.z_in - _WELL_GAP
        if self.z_well < 0.3 + margin:
            raise ValueError("tyre_width/track_inset leave too little body between the wheels")
        if self.W0 - _LOW_IN - _SILL_R - (self.z_well + 0.01) < 0.05 + margin:
            raise ValueError("track_inset + tyre_width too small: the wheel well has no room")
        self.arch_lo = self.d_axle - self.dx_arch
        self.arch_hi = self.d_axle + self.dx_arch
        if self.arch_lo[0] < p.nose_radius + 0.05 + margin:
            raise ValueError("front_overhang too short for the front wheel arch and nose_radius")
        if self.arch_hi[1] > l - p.tail_radius - 0.05 - margin:
            raise ValueError("wheelbase too long: rear wheel arch reaches tail_radius")
        if self.arch_lo[1] - self.arch_hi[0] < 1.0 + margin:
            raise ValueError("wheelbase too short for the wheel arches")

        # Side silhouette (top of the sections) as a piecewise-linear function of d.
        self.d2 = p.hood_length * l
        hood_h = p.hood_height * h
        roof_front, roof_rear = h - p.roof_arch, h - 1.3 * p.roof_arch
        self.d3 = self.d2 + (roof_front - hood_h) / math.tan(math.radians(p.windshield_angle))
        self.d4 = p.roof_end * l
        if self.d2 < _NOSE_LEN + 0.15:
            raise ValueError("hood_length too short")
        if p.hood_height > p.beltline:
            raise ValueError("hood_height must not exceed beltline (the hood has no glass)")
        if p.nose_height > p.hood_height - 0.04 / h:
            raise ValueError("nose_height must be below hood_height")
        if self.d4 - self.d3 < 0.3 + margin:
            raise ValueError("roof_end too close to the windshield top (windshield_angle, hood_length)")
        if h - self.B0 < 0.3 + margin:
            raise ValueError("beltline too high: greenhouse under 0.3 m")
        xs = [0.0, _NOSE_LEN, self.d2, self.d3, 0.5 * (self.d3 + self.d4), self.d4]
        ys = [p.nose_height * h, hood_h - 0.06, hood_h, roof_front, h, roof_rear]
        if self.pickup:
            rail = self.beltline_at(np.array(self.d4)).item()
            self.d5 = self.d4 + (roof_rear - rail - _HOOD_CROWN) / math.tan(math.radians(p.rear_window_angle))
            self.d_back = self.d5 + _SMOOTH  # last cab station: the silhouette is down at the rail
            self.d_bed = self.d_back + _BED_WALL
            self.d_tg_in = self.d_bed + p.bed_length * l
            self.d_tg_out = l - p.tail_radius
            self.floor = p.bed_floor * h
            xs += [self.d5, l]
            ys += [rail + _HOOD_CROWN, self.beltline_at(np.array(l)).item() + _HOOD_CROWN]
            if self.d_bed > self.arch_lo[1] - 0.1 - margin:
                raise ValueError("roof_end too far back: the cab reaches the rear wheel arch")
            if self.d_back - self.arch_hi[0] < 1.0 + margin:
                raise ValueError("roof_end too far forward: the cab is too short")
            if self.d_tg_in < self.arch_hi[1] + 0.1 + margin:
                raise ValueError("bed_length too short: the bed must cover the rear wheel arch")
            tg = self.d_tg_out - self.d_tg_in
            if not (0.03 + margin <= tg <= 0.3):
                raise ValueError(f"bed_length inconsistent with tail_radius: tailgate {tg:.3f} m thick")
            if self.floor < self.u_ceil_max + 0.06 + margin:
                raise ValueError("bed_floor too low for the rear wheel arch")
            if self.floor > self.B0 - 0.15:
                raise ValueError("bed_floor too high: the bed is under 0.15 m deep")
        else:
            deck_h = p.deck_height * h
            self.d5 = self.d4 + (roof_rear - deck_h) / math.tan(math.radians(p.rear_window_angle))
            d6 = max(l - 0.14, 0.5 * (self.d5 + l))
            xs += [self.d5, d6, l]
            ys += [deck_h, deck_h - 0.015, p.tail_height * h]
            if self.d5 > l - 0.04:
                raise ValueError("rear_window_angle/roof_end: the rear window runs past the tail")
            if deck_h > self.beltline_at(np.array(self.d5)).item() + 1e-9:
                raise ValueError("deck_height must not exceed the beltline at the rear window base")
            if p.tail_height > p.deck_height:
                raise ValueError("tail_height must not exceed deck_height")
        if p.tail_height * h > self.beltline_at(np.array(l)).item() and not self.pickup:
            raise ValueError("tail_height must be below the beltline (no glass on the rear face)")
        self.sil_d = np.array(xs)
        self.sil_t = np.array(ys)
        if np.any(np.diff(self.sil_d) <= 0.02):
            raise ValueError("silhouette key points out of order (hood_length, roof_end, angles)")
        self.bottom_d = np.array([0.0, 0.5 * self.arch_lo[0], 0.5 * (self.arch_hi[1] + l), l])
        self.bottom_u = np.array([self.clr + _FRONT_LIFT, self.clr, self.clr, self.clr + _REAR_LIFT])

        self._place_stations()
        self._station_values(margin)

    def beltline_at(self, d: np.ndarray) -> np.ndarray:
        rise = np.clip((d - self.d2) / (self.l - self.d2), 0.0, 1.0)
        return self.B0 + self.p.beltline_rise * rise

    # --- stations -------------------------------------------------------------------------------

    def _density_stations(self, a: float, b: float, n: int) -> np.ndarray:
        """n intervals on [a, b], denser where the silhouette bends (continuous in the params)."""
        turns = np.abs(np.diff(np.arctan(np.diff(self.sil_t) / np.diff(self.sil_d))))
        s = np.linspace(a, b, 200)
        rho = np.ones_like(s)
        for dk, tk in zip(self.sil_d[1:-1], turns):
            rho += 3.0 * tk * np.exp(-(((s - dk) / 0.15) ** 2))
        cum = np.concatenate([[0.0], np.cumsum(0.5 * (rho[1:] + rho[:-1]) * np.diff(s))])
        out = np.interp(np.linspace(0.0, cum[-1], n + 1), cum, s)
        out[0], out[-1] = a, b
        return out

    def _arch_stations(self, k: int, n: int) -> np.ndarray:
        """Arch lead-in, n intervals uniform in angle over the half circle, lead-out.

        Uniform angles keep the chords between stations within a few mm of the circle, well clear
        of the tyre.
        """
        th = np.linspace(0.0, math.pi, n + 1)
        arc = self.d_axle[k] - self.R_arch * np.cos(th)
        return np.concatenate([[self.arch_lo[k]], arc, [self.arch_hi[k]]])

    def _place_stations(self) -> None:
        l, p = self.l, self.p
        phi = np.linspace(0.0, math.pi / 2, 4)
        nose = p.nose_radius * (1.0 - np.cos(phi))
        tail = (l - p.tail_radius * (1.0 - np.cos(phi)))[::-1]
        segs: list[tuple[np.ndarray, str]] = [
            (nose, "closed"),
            (self._density_stations(p.nose_radius, self.arch_lo[0], 3)[1:], "closed"),
            (self._arch_stations(0, 7)[1:], "closed"),
        ]
        if self.pickup:
            segs += [
                (self._density_stations(self.arch_hi[0], self.d4, 9)[1:], "closed"),
                (np.linspace(self.d4, self.d_back, 3)[1:], "closed"),
                (self._density_stations(self.d_bed, self.arch_lo[1], 3), "bed"),
                (self._arch_stations(1, 7)[1:], "bed"),
                (np.linspace(self.arch_hi[1], self.d_tg_in, 3)[1:], "bed"),
                (tail, "tailgate"),
            ]
        else:
            segs += [
                (self._density_stations(self.arch_hi[0], self.arch_lo[1], 13)[1:], "closed"),
                (self._arch_stations(1, 7)[1:], "closed"),
                (self._density_stations(self.arch_hi[1], l - p.tail_radius, 5)[1:-1], "closed"),
                (tail, "closed"),
            ]
        self.d = np.concatenate([s for s, _ in segs])
        self.kind = np.concatenate([[k] * len(s) for s, k in segs])
        self.d[0], self.d[-1] = 0.0, l  # the tips are exactly at the box ends
        if np.any(np.diff(self.d) < 0.004):
            raise ValueError("stations collapse: check nose_radius, tail_radius and the overhangs")

    def _station_values(self, margin: float) -> None:
        p, d, l = self.p, self.d, self.l
        # Plan view: body half width with elliptic rounding of the four corners.
        W = np.full_like(d, self.W0)
        front = d < p.nose_radius
        t = 1.0 - d[front] / p.nose_radius
        W[front] = self.W0 * (_TIP_WIDTH + (1 - _TIP_WIDTH) * np.sqrt(np.clip(1 - t * t, 0, 1)))
        rear = d > l - p.tail_radius
        t = 1.0 - (l - d[rear]) / p.tail_radius
        W[rear] = self.W0 * (_TIP_WIDTH + (1 - _TIP_WIDTH) * np.sqrt(np.clip(1 - t * t, 0, 1)))
        self.W = W
        self.u0 = np.interp(d, self.bottom_d, self.bottom_u)
        # Wheel arch ceiling over each station (arch height a above the body bottom, 0 elsewhere).
        a = np.zeros_like(d)
        for dk in self.d_axle:
            dx = np.clip(np.abs(d - dk), 0.0, self.R_arch)
            ceil = self.r + np.sqrt(np.maximum(self.R_arch ** 2 - dx ** 2, 0.0))  # dx <= R_arch: rounding only
            inside = np.abs(d - dk) <= self.R_arch + 1e-9
            a = np.where(inside, np.maximum(a, ceil - self.u0), a)
        self.a = np.maximum(a, 0.0)
        self.B = self.beltline_at(d)
        # Silhouette; the part above the beltline is rescaled so the roof peak is exactly h.
        T = _smooth_pl(d, self.sil_d, self.sil_t, _SMOOTH)
        top = T.max()
        if top <= self.B0 + 0.2:
            raise ValueError("roof too low over the beltline")
        above = T > self.B0
        T[above] = self.B0 + (T[above] - self.B0) * (self.h - self.B0) / (top - self.B0)
        tg = self.kind == "tailgate"
        T[tg] = self.B[tg] + _HOOD_CROWN
        self.T = T
        S = np.minimum(self.B, T - _HOOD_CROWN)
        bed = self.kind == "bed"
        S[bed] = self.B[bed]
        self.S = S
        self.gamma = np.where(bed | tg, 0.0, _smoothstep((T - S - _HOOD_CROWN - 0.01) / 0.08))
        # Widest line: constant along the car where the section allows (no ripple over the arches).
        u_lo = self.u0 + self.a + _SILL_R
        u_hi = S - _SHOULDER_R
        if np.any(u_hi - u_lo < 0.03 + margin):
            raise ValueError("wheel_radius/ground_clearance too large for the hood_height/beltline")
        u_nom = self.u_ceil_max + _SILL_R + 0.4 * (self.B0 - _SHOULDER_R - self.u_ceil_max - _SILL_R)
        self.u_w = np.clip(u_nom, u_lo + 0.25 * (u_hi - u_lo), u_hi - 0.25 * (u_hi - u_lo))
        # The roof must keep some width after the glass leans in.
        z_sh = _TIP_WIDTH * self.W0 - _SIDE_IN - _SHOULDER_R
        roof_z = z_sh - p.shoulder_inset - p.tumblehome * (self.h - self.B0 + _ROOF_R) - _ROOF_R
        if roof_z < 0.15 + margin:
            raise ValueError("tumblehome/shoulder_inset too large: the roof gets too narrow")


# --- sections --------------------------------------------------------------------------------------


def _half_section(L: _Layout, i: int) -> np.ndarray:
    """(N_HALF, 2) points (z, u) of station i from the bottom centre to the top centre.

    The lower chain (points 0..9) has z non-decreasing, the upper chain (9..) z strictly
    decreasing, so the section is a simple polygon, and so is any blend of two sections.
    """
    p = L.p
    W, u0, a, S, T, g = L.W[i], L.u0[i], L.a[i], L.S[i], L.T[i], L.gamma[i]
    pts = np.empty((_N_HALF, 2))
    c0z = W - _LOW_IN - _SILL_R  # inner end of the sill corner
    zw = min(L.z_well, 0.7 * c0z)  # near the tips the body is narrower than the well line
    pts[0] = (0.0, u0)
    pts[1] = (0.5 * zw, u0)
    pts[2] = (zw, u0)
    # Well wall: vertical under the arches, laid flat along the bottom where there is no arch.
    rho = min(1.0, a / 0.03)
    q = np.array([zw + (1.0 - rho) * 0.5 * (c0z - zw) + rho * 0.01, u0 + a])
    pts[3] = 0.5 * (pts[2] + q)
    pts[4] = q
    pts[5] = (c0z, u0 + a)
    cu = u0 + a + _SILL_R
    pts[6] = (c0z + _SILL_R * math.sin(math.pi / 4), cu - _SILL_R * math.cos(math.pi / 4))
    pts[7] = (W - _LOW_IN, cu)
    u_w, u_hi = L.u_w[i], S - _SHOULDER_R
    pts[8] = (W - 0.25 * _LOW_IN, 0.5 * (cu + u_w))
    pts[9] = (W, u_w)
    pts[10] = (W - 0.25 * _SIDE_IN, 0.5 * (u_w + u_hi))
    pts[11] = (W - _SIDE_IN, u_hi)
    z_sh = W - _SIDE_IN - _SHOULDER_R
    pts[12] = (z_sh + _SHOULDER_R * math.cos(math.pi / 4), u_hi + _SHOULDER_R * math.sin(math.pi / 4))
    pts[13] = (z_sh, S)
    if L.kind[i] == "bed":
        pts[14:] = _bed_top(z_sh, S, L.floor)
    else:
        top = _flat_top(z_sh, S, T)
        if g > 0.0:
            top = (1.0 - g) * top + g * _greenhouse_top(z_sh, S, T, p)
        pts[14:] = top
    return pts


def _flat_top(z_sh: float, S: float, T: float) -> np.ndarray:
    """Crowned panel (hood, boot lid) from the shoulder to the centre, points even in z."""
    z = z_sh * (1.0 - np.arange(1, _N_TOP + 1) / _N_TOP)
    return np.stack([z, S + (T - S) * (1.0 - (z / z_sh) ** 2)], axis=1)


def _greenhouse_top(z_sh: float, S: float, T: float, p: CarParams) -> np.ndarray:
    """Window seal, side glass leaning in, rounded roof rail, crowned roof."""
    H = T - S
    e = min(_LEDGE, 0.2 * H)
    crown = min(p.roof_crown, 0.15 * H)
    rr = min(_ROOF_R, 0.3 * H)
    te = T - crown
    g0 = np.array([z_sh - p.shoulder_inset, S + e])
    g1 = np.array([g0[0] - p.tumblehome * (te - rr - g0[1]), te - rr])
    out = [g0 + t * (g1 - g0) for t in (0.0, 0.25, 0.5, 0.75, 1.0)]
    ctrl = np.array([g1[0] - p.tumblehome * rr, te])
    end = np.array([ctrl[0] - rr, te])
    out += [0.25 * g1 + 0.5 * ctrl + 0.25 * end, end]
    for k in (1, 2, 3):
        z = end[0] * (1.0 - k / 3)
        out.append(np.array([z, te + crown * (1.0 - (z / end[0]) ** 2)]))
    return np.array(out)


def _bed_top(z_sh: float, S: float, floor: float) -> np.ndarray:
    """Pickup bed: rail top, inner wall (with a little draft) down to the floor, floor."""
    b0 = np.array([z_sh - _RAIL_W, S])
    b1 = np.array([b0[0] - 0.02, floor + _FLOOR_R])
    out = [b0 + t * (b1 - b0) for t in (0.0, 0.25, 0.5, 0.75, 1.0)]
    ctrl = np.array([b1[0] - 0.005, floor])
    end = np.array([b1[0] - _FLOOR_R, floor])
    out += [0.25 * b1 + 0.5 * ctrl + 0.25 * end, end]
    out += [np.array([end[0] * (1.0 - k / 3), floor]) for k in (1, 2, 3)]
    return np.array(out)


def _ring(half: np.ndarray) -> np.ndarray:
    """Full closed section from a half: +z side bottom to top, then the -z side back down."""
    mirror = half[-2:0:-1].copy()
    mirror[:, 0] *= -1.0
    return np.concatenate([half, mirror])


def _tube(rings: list[np.ndarray], centres: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface through rings (each (N, 3)) with a fan at each end, outward oriented."""
    n_r, N = len(rings), len(rings[0])
    verts = np.concatenate(rings + [centres[0][None], centres[1][None]])
    j = np.arange(N)
    j1 = (j + 1) % N
    faces = []
    for i in range(n_r - 1):
        a, b = i * N, (i + 1) * N
        faces.append(np.stack([a + j, a + j1, b + j1], axis=1))
        faces.append(np.stack([a + j, b + j1, b + j], axis=1))
    c0, c1 = n_r * N, n_r * N + 1
    last = (n_r - 1) * N
    faces.append(np.stack([np.full(N, c0), j1, j], axis=1))
    faces.append(np.stack([np.full(N, c1), last + j, last + j1], axis=1))
    faces = np.concatenate(faces)
    tri = verts[faces]
    signed = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if signed < 0:  # make the normals point out
        faces = faces[:, ::-1]
    return verts, faces


def _wheel(x: float, r: float, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    # Angles start at the bottom so one vertex touches the ground exactly (u = 0).
    th = -math.pi / 2 + 2 * math.pi * np.arange(_WHEEL_SEGMENTS) / _WHEEL_SEGMENTS
    circle = np.stack([x + r * np.cos(th), -(r + r * np.sin(th))], axis=1)
    rings = [np.column_stack([circle, np.full(_WHEEL_SEGMENTS, z)]) for z in (z0, z1)]
    return _tube(rings, (np.array([x, -r, z0]), np.array([x, -r, z1])))


# --- the mesh ----------------------------------------------------------------------------------


@dataclass
class CarMesh:
    """A car mesh in the object frame with one material id per face."""

    mesh: trimesh.Trimesh
    face_material: np.ndarray  # (F,) int16, ids of synthetic.materials
    params: CarParams

    @property
    def dimensions(self) -> tuple[float, float, float]:
        """KITTI's (h, w, l) order."""
        return (self.params.height, self.params.width, self.params.length)


def build_car_mesh(params: CarParams) -> CarMesh:
    """Deterministic mesh of one car: the lofted body and four wheels."""
    L = _Layout(params)
    l, n_st = L.l, len(L.d)
    halves = [_half_section(L, i) for i in range(n_st)]
    rings2d = [_ring(h) for h in halves]
    N = len(rings2d[0])

    def to3d(ring: np.ndarray, d: float) -> np.ndarray:
        return np.column_stack([np.full(len(ring), l / 2 - d), -ring[:, 1], ring[:, 0]])

    # End caps: concentric flat rings around the middle of the end section, then a fan.
    def cap(ring: np.ndarray, d: float) -> tuple[list[np.ndarray], np.ndarray]:
        c = np.array([0.0, 0.5 * (ring[:, 1].min() + ring[:, 1].max())])
        inner = [to3d(c + s * (ring - c), d) for s in _CAP_SCALES]
        return inner, np.array([l / 2 - d, -c[1], 0.0])

    front_inner, front_c = cap(rings2d[0], 0.0)
    rear_inner, rear_c = cap(rings2d[-1], l)
    n_cap = len(_CAP_SCALES)
    rings = front_inner[::-1] + [to3d(r, d) for r, d in zip(rings2d, L.d)] + rear_inner
    body_v, body_f = _tube(rings, (front_c, rear_c))
    body_mat = _body_materials(L, len(body_f), n_cap, N)

    parts_v, parts_f, parts_m = [body_v], [body_f], [body_mat]
    offset = len(body_v)
    for dk in L.d_axle:
        for z0, z1 in ((L.z_in, L.z_out), (-L.z_out, -L.z_in)):
            v, f = _wheel(l / 2 - dk, L.r, z0, z1)
            parts_v.append(v)
            parts_f.append(f + offset)
            parts_m.append(np.full(len(f), TYRE, np.int16))
            offset += len(v)
    verts = np.concatenate(parts_v)
    faces = np.concatenate(parts_f).astype(np.int64)

    # Exact bounds: the construction already hits them; this removes floating-point residue.
    target = np.array([[-l / 2, -L.h, -L.w / 2], [l / 2, 0.0, L.w / 2]])
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    scale = (target[1] - target[0]) / (hi - lo)
    if np.any(np.abs(scale - 1.0) > 1e-6):
        raise RuntimeError(f"car bounds off by more than rounding: scale {scale}")
    verts = target[0] + (verts - lo) * scale
    mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
    return CarMesh(mesh=mesh, face_material=np.concatenate(parts_m).astype(np.int16), params=params)


def _body_materials(L: _Layout, n_faces: int, n_cap: int, N: int) -> np.ndarray:
    """Material per body face from its place in the tube: station pair and section edge.

    Working from the construction rather than from positions keeps every region a clean band of
    quads that moves with the shape.
    """
    p = L.p
    n_tube = 2 * N * (len(L.d) + 2 * n_cap - 1)
    mat = np.full(n_faces, PAINT, np.int16)
    # Tube faces come in blocks of 2N per ring pair; within a block, the quad index is j.
    idx = np.arange(n_tube)
    pair = idx // (2 * N)
    j = (idx % (2 * N)) % N
    edge = np.where(j < _N_HALF - 1, j + 1, N - j)  # half-section point at which the edge ends
    s0 = pair - n_cap  # station pair (s0, s0 + 1); outside [0, n_st - 2] for cap rings
    inside = (s0 >= 0) & (s0 <= len(L.d) - 2)
    s0c = np.clip(s0, 0, len(L.d) - 2)
    d_mid = 0.5 * (L.d[s0c] + L.d[s0c + 1])
    g_min = np.minimum(L.gamma[s0c], L.gamma[s0c + 1])

    cabin = L.d5 if not L.pickup else L.d_back
    windshield = (d_mid > L.d2 + 0.05) & (d_mid < L.d3 - 0.02)
    rear_window = (d_mid > L.d4 - 0.05) & (d_mid < cabin - 0.03)
    roof_glass = inside & np.isin(edge, list(_E_ROOF)) & (g_min > 0.3) & (windshield | rear_window)

    side_start = L.d2 + 0.3 * (L.d3 - L.d2)
    side_end = L.d4 - (0.05 if p.car_class == "sedan" else 0.1)
    side = (d_mid > side_start) & (d_mid < side_end)
    pillars = [L.d3 + 0.4 * (side_end - L.d3)]  # B-pillar
    if p.car_class in ("wagon", "suv", "van"):  # C-pillar ahead of the rear quarter window
        pillars.append(pillars[0] + 0.6 * (side_end - pillars[0]))
    for c in pillars:
        # A pillar is at least one station interval wide, so it never falls between stations.
        spans = (L.d[s0c] <= c) & (L.d[s0c + 1] >= c)
        side &= ~spans & (np.abs(d_mid - c) > 0.05)
    side_glass = inside & np.isin(edge, list(_E_GH_SIDE)) & (g_min > 0.5) & side
    mat[:n_tube][roof_glass | side_glass] = GLASS

    # Lamps where the nose and tail roundings wrap the corners, on the band just under the
    # shoulder (the top of the upper body side and the shoulder's lower half), continuing onto
    # the outer ring of the flat end caps.
    band = np.isin(edge, list(_E_LAMP))
    head = band & (s0 >= -1) & (s0 <= 1)
    tail = band & (s0 >= len(L.d) - 3) & (s0 <= len(L.d) - 1)
    tube = mat[:n_tube]
    tube[head & (tube == PAINT)] = LIGHT_FRONT
    tube[tail & (tube == PAINT)] = LIGHT_REAR
    return mat


# --- sampling ---------------------------------------------------------------------------------------


def sample_car_params(seed: int, car_class: str | None = None) -> CarParams:
    """Deterministic car parameters for a seed; the class is drawn by the seed when not given.

    The class draw always happens first, so ``sample_car_params(s)`` equals
    ``sample_car_params(s, its_class)``.
    """
    rng = np.random.default_rng(seed)
    drawn = CAR_CLASSES[int(rng.choice(len(CAR_CLASSES), p=CLASS_FREQUENCIES))]
    cls = drawn if car_class is None else car_class
    if cls not in CAR_CLASSES:
        raise ValueError(f"car_class must be one of {CAR_CLASSES}, got {cls!r}")
    ranges = _CLASS_RANGES[cls]
    for _ in range(200):
        v = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in ranges.items()}
        h = v["height"]
        if cls == "pickup":
            v["deck_height"] = v["beltline"]
            v["tail_height"] = v["beltline"]
        else:
            # The deck sits a little under the beltline where the rear window ends (~80 % back).
            v["deck_height"] = v["beltline"] + 0.7 * v["beltline_rise"] / h - float(rng.uniform(0.005, 0.03))
            v["tail_height"] = min(v["tail_height"], v["deck_height"] - 0.02)
            v["bed_length"] = 0.0
            v["bed_floor"] = 0.0
        if cls == "pickup":  # the bed runs from the cab back to the tailgate
            bed = _pickup_bed_length(v)
            if bed is None:
                continue
            v["bed_length"] = bed
        try:
            params = CarParams(car_class=cls, seed=int(seed), **v)
            _Layout(params, margin=0.02)  # keep slack so rounding the dimensions stays valid
            return params
        except ValueError:
            continue
    raise RuntimeError(f"no valid {cls} parameters for seed {seed}")  # pragma: no cover


def _pickup_bed_length(v: dict) -> float | None:
    """Bed length that leaves a tailgate of _TAILGATE between the bed and the tail rounding."""
    l, h = v["length"], v["height"]
    d2, d4 = v["hood_length"] * l, v["roof_end"] * l
    rail = v["beltline"] * h + v["beltline_rise"] * min(max((d4 - d2) / (l - d2), 0.0), 1.0)
    roof_rear = h - 1.3 * v["roof_arch"]
    d5 = d4 + (roof_rear - rail - _HOOD_CROWN) / math.tan(math.radians(v["rear_window_angle"]))
    bed = (l - v["tail_radius"] - _TAILGATE - (d5 + _SMOOTH + _BED_WALL)) / l
    return bed if 0.2 <= bed <= 0.45 else None


def make_car(seed: int, car_class: str | None = None) -> CarMesh:
    """The car of a seed: build_car_mesh(sample_car_params(seed, car_class))."""
    return build_car_mesh(sample_car_params(seed, car_class))
