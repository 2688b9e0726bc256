"""The human body as capsules: body points, the segments between them, default radii, and the
body map that says which tracker object gives which point.

Pure (no bus, no I/O). Points are named ``left_``/``right_`` + ``shoulder``, ``elbow``,
``wrist``, ``hand_tip``, ``hip``, and ``neck``, ``head_top``. A segment exists for a person when
the points it needs are mapped:

==============  =================================  ===========================
segment         from -> to                         needs
==============  =================================  ===========================
<side>_upper_arm  shoulder -> elbow
<side>_forearm    elbow -> wrist
<side>_hand       wrist -> hand tip
shoulders       left shoulder -> right shoulder
torso           neck -> hip centre                 neck and at least one hip
head            neck -> head top
==============  =================================  ===========================

Default radii (``DEFAULT_RADII_M``) enclose a large adult: each is the 95th-percentile male
value of the girth or breadth named beside it in the 2012 U.S. Army Anthropometric Survey
(ANSUR II: C. C. Gordon et al., *2012 Anthropometric Survey of U.S. Army Personnel: Methods
and Summary Statistics*, NATICK/TR-15/007, 2014), turned into a radius (girth / 2 pi, or half a
breadth) and rounded up to 5 mm. **Not verified**: the percentile values beside each radius
were written from memory of that report; its tables could not be read where this was written,
so check them against the report before relying on them. Markers sit on the skin, joint
centres are inside the limb, so a per-person calibration (``cellguard calibrate-body``) should
replace them where it can.

Partly tracked people: the segments a person's map cannot give are *not watched*
(``not_watched``); ``envelope_for`` gives a declared conservative envelope (a sphere around the
most central tracked point, radius = the longest body chain that can reach out from it) that
covers them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

SIDES = ("left", "right")
SIDE_POINTS = ("shoulder", "elbow", "wrist", "hand_tip", "hip")
BODY_POINTS = tuple(f"{s}_{p}" for s in SIDES for p in SIDE_POINTS) + ("neck", "head_top")
HIP_CENTRE = "hip_centre"    # derived: the mean of the mapped hips

# name -> (from point, to point)
SEGMENTS: dict[str, tuple[str, str]] = {}
for _s in SIDES:
    SEGMENTS[f"{_s}_upper_arm"] = (f"{_s}_shoulder", f"{_s}_elbow")
    SEGMENTS[f"{_s}_forearm"] = (f"{_s}_elbow", f"{_s}_wrist")
    SEGMENTS[f"{_s}_hand"] = (f"{_s}_wrist", f"{_s}_hand_tip")
SEGMENTS["shoulders"] = ("left_shoulder", "right_shoulder")
SEGMENTS["torso"] = ("neck", HIP_CENTRE)
SEGMENTS["head"] = ("neck", "head_top")
SEGMENT_NAMES = tuple(SEGMENTS)

# Radius per segment kind (metres) and the ANSUR II measurement it comes from (95th pct male;
# the values in brackets are unverified, see the module docstring).
DEFAULT_RADII_M: dict[str, float] = {
    "upper_arm": 0.065,   # biceps circumference, flexed (~405 mm)
    "forearm": 0.055,     # forearm circumference, flexed (~335 mm)
    "hand": 0.065,        # hand breadth (~97 mm) around the wrist-tip axis, plus the thumb; = the arm source's default
    "shoulders": 0.075,   # shoulder (deltoid) depth about the biacromial line
    "torso": 0.19,        # chest breadth (~370 mm), half
    "head": 0.11,         # head length (~210 mm), half
}
RADIUS_SOURCE = "ANSUR II (Gordon et al. 2014, NATICK/TR-15/007), 95th-percentile male, rounded up"

# Segment lengths of a large adult (metres) for the envelope's reach (ANSUR II, 95th pct male,
# rounded up): acromion-radiale, radiale-stylion, hand length, biacromial breadth.
REACH_LENGTHS_M = {"upper_arm": 0.40, "forearm": 0.30, "hand": 0.22, "shoulders": 0.45, "torso": 0.60, "head": 0.30}


def segment_kind(name: str) -> str:
    for side in SIDES:
        if name.startswith(side + "_"):
            return name[len(side) + 1:]
    return name


class BodyMapError(ValueError):
    """A body map that cannot be used; the message names the person, point and valid names."""


# A labelled marker's tracker key: "marker:<marker set>/<marker name>" (NatNet's marker sets);
# rigid bodies keep their own names as keys.
MARKER_PREFIX = "marker:"


def marker_key(marker_set: str, marker: str) -> str:
    return f"{MARKER_PREFIX}{marker_set}/{marker}"


def describe_key(key: str) -> str:
    """A tracker key as a person reads it: "rigid body 'x'" or "marker 'set/name'"."""
    if key.startswith(MARKER_PREFIX):
        return f"marker {key[len(MARKER_PREFIX):]!r}"
    return f"rigid body {key!r}"


@dataclass(frozen=True)
class PointSource:
    """Where one body point comes from: a tracker rigid body and an offset in its frame (m), or
    a labelled marker (``rigid_body`` is then its ``marker_key``; a marker has no orientation,
    so no offset)."""

    rigid_body: str
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def has_offset(self) -> bool:
        return any(v != 0.0 for v in self.offset_m)

    @property
    def is_marker(self) -> bool:
        return self.rigid_body.startswith(MARKER_PREFIX)


@dataclass(frozen=True)
class PersonMap:
    person_id: str
    points: tuple[tuple[str, PointSource], ...]      # (point name, source), in BODY_POINTS order
    segments: tuple[str, ...]                         # segment names this map gives
    radii_m: tuple[tuple[str, float], ...]            # (segment, radius)

    def point_names(self) -> tuple[str, ...]:
        return tuple(p for p, _ in self.points)

    def not_watched(self) -> tuple[str, ...]:
        return tuple(s for s in SEGMENT_NAMES if s not in self.segments)


@dataclass(frozen=True)
class BodyMap:
    people: tuple[PersonMap, ...]

    def rigid_bodies(self) -> tuple[str, ...]:
        return tuple(sorted({src.rigid_body for p in self.people for _, src in p.points}))

    def markers(self) -> tuple[str, ...]:
        """The marker keys the map uses (``marker_key``)."""
        return tuple(k for k in self.rigid_bodies() if k.startswith(MARKER_PREFIX))

    def check_offered(self, offered) -> None:
        """Refuse rigid body or marker names the tracker does not offer (names them and what it
        offers, of the same kind)."""
        offered = set(offered)
        for person in self.people:
            for point, src in person.points:
                if src.rigid_body not in offered:
                    same_kind = sorted((k[len(MARKER_PREFIX):] for k in offered if k.startswith(MARKER_PREFIX))
                                       if src.is_marker else (k for k in offered if not k.startswith(MARKER_PREFIX)))
                    kind = "markers" if src.is_marker else "rigid bodies"
                    raise BodyMapError(
                        f"body_map.{person.person_id}.{point}: {describe_key(src.rigid_body)} is not offered by the "
                        f"tracker; it offers {kind}: {', '.join(same_kind) or '(none)'}")


def _point_source(value, where: str) -> PointSource:
    if isinstance(value, str):
        if not value:
            raise BodyMapError(f"{where}: empty rigid body name")
        if value.startswith(MARKER_PREFIX):
            raise BodyMapError(f"{where}: {value!r}: give a labelled marker as {{marker: \"<set>/<name>\"}}")
        return PointSource(value)
    if isinstance(value, Mapping) and "marker" in value:
        unknown = sorted(set(value) - {"marker"})
        if unknown:
            raise BodyMapError(f"{where}.{unknown[0]}: not valid with marker (a labelled marker has no "
                               "orientation, so no offset_m); give {marker: \"<marker set>/<marker name>\"}")
        name = value["marker"]
        if not isinstance(name, str) or name.count("/") != 1 or not all(name.split("/")):
            raise BodyMapError(f"{where}.marker: expected \"<marker set>/<marker name>\", got {name!r}")
        return PointSource(marker_key(*name.split("/")))
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - {"rigid_body", "offset_m"})
        if unknown:
            raise BodyMapError(f"{where}.{unknown[0]}: unknown key; valid: rigid_body, offset_m, or marker")
        name = value.get("rigid_body")
        if not isinstance(name, str) or not name:
            raise BodyMapError(f"{where}.rigid_body: required (the tracker's rigid body name)")
        off = value.get("offset_m", (0.0, 0.0, 0.0))
        try:
            off = tuple(float(v) for v in off)
        except (TypeError, ValueError):
            raise BodyMapError(f"{where}.offset_m: expected 3 numbers (metres, rigid body frame), got {off!r}") from None
        if len(off) != 3 or not all(math.isfinite(v) and abs(v) <= 2.0 for v in off):
            raise BodyMapError(f"{where}.offset_m: expected 3 finite numbers within 2 m, got {off!r}")
        return PointSource(name, off)
    raise BodyMapError(f"{where}: expected a rigid body name, {{rigid_body, offset_m}} or {{marker}}, got {value!r}")


def segments_from_points(points) -> tuple[str, ...]:
    have = set(points)
    if "left_hip" in have or "right_hip" in have:
        have.add(HIP_CENTRE)
    return tuple(s for s, (a, b) in SEGMENTS.items() if a in have and b in have)


def parse_person(person_id: str, spec, *, radii_m: Mapping | None = None) -> PersonMap:
    """One person's map: ``{point: rigid_body | {rigid_body, offset_m} | {marker}}`` plus optional
    ``radii_m: {segment or kind: metres}``."""
    where = f"body_map.{person_id}"
    if not isinstance(spec, Mapping):
        raise BodyMapError(f"{where}: expected an object of body points, got {type(spec).__name__}")
    spec = dict(spec)
    own_radii = spec.pop("radii_m", {}) or {}
    if not isinstance(own_radii, Mapping):
        raise BodyMapError(f"{where}.radii_m: expected an object {{segment: metres}}")
    points = []
    used: dict[tuple, str] = {}
    for point, value in spec.items():
        if point not in BODY_POINTS:
            raise BodyMapError(f"{where}.{point}: unknown body point; valid: {', '.join(BODY_POINTS)}")
        src = _point_source(value, f"{where}.{point}")
        key = (src.rigid_body, src.offset_m)
        if key in used:
            raise BodyMapError(f"{where}.{point}: {describe_key(src.rigid_body)}"
                               f"{'' if src.is_marker else ' (same offset)'} already gives {used[key]}: a point given twice")
        used[key] = point
        points.append((point, src))
    if not points:
        raise BodyMapError(f"{where}: no body points")
    points.sort(key=lambda ps: BODY_POINTS.index(ps[0]))
    names = [p for p, _ in points]
    segments = segments_from_points(names)
    used_points = {pt for s in segments for pt in SEGMENTS[s]}
    if "torso" in segments:
        used_points |= {"left_hip", "right_hip"}
    for p in names:
        if p not in used_points:
            needs = sorted({(b if a == p else a) for s, (a, b) in SEGMENTS.items() if p in (a, b)} - {HIP_CENTRE})
            if p.endswith("_hip"):
                needs = ["neck"]
            raise BodyMapError(f"{where}.{p}: no segment can use it: a segment needs one of "
                               f"{', '.join(needs)} too (missing point)")
    merged = dict(radii_m or {})
    merged.update(own_radii)
    radii = []
    for s in segments:
        r = merged.get(s, merged.get(segment_kind(s), DEFAULT_RADII_M[segment_kind(s)]))
        try:
            r = float(r)
        except (TypeError, ValueError):
            raise BodyMapError(f"{where}.radii_m.{s}: not a number: {r!r}") from None
        if not (math.isfinite(r) and 0.0 < r <= 1.0):
            raise BodyMapError(f"{where}.radii_m.{s}: {r} must be within (0, 1] m")
        radii.append((s, r))
    for key in merged:
        if key not in SEGMENT_NAMES and key not in DEFAULT_RADII_M:
            raise BodyMapError(f"{where}.radii_m.{key}: unknown segment; valid: "
                               f"{', '.join(SEGMENT_NAMES + tuple(DEFAULT_RADII_M))}")
    return PersonMap(person_id, tuple(points), segments, tuple(radii))


def parse_body_map(spec, *, radii_m: Mapping | None = None) -> BodyMap:
    """``{person_id: {point: rigid body, ...}, ...}`` -> BodyMap; BodyMapError naming the bad entry."""
    if not isinstance(spec, Mapping) or not spec:
        raise BodyMapError("body_map: expected an object {person_id: {body point: rigid body name}}, got "
                           f"{spec!r}")
    people = []
    owner: dict[str, str] = {}
    for person_id, person_spec in spec.items():
        if not person_id or "/" in person_id:
            raise BodyMapError(f"body_map: person id {person_id!r} must be non-empty without '/'")
        person = parse_person(person_id, person_spec, radii_m=radii_m)
        for point, src in person.points:
            other = owner.get(src.rigid_body)
            if other is not None and other != person_id:
                raise BodyMapError(f"body_map.{person_id}.{point}: {describe_key(src.rigid_body)} already belongs "
                                   f"to {other}")
            owner[src.rigid_body] = person_id
        people.append(person)
    return BodyMap(tuple(people))


# ---------------------------------------------------------------- envelope for partial tracking
ENVELOPE_ANCHORS = ("neck", "left_shoulder", "right_shoulder", HIP_CENTRE, "left_elbow", "right_elbow",
                    "left_wrist", "right_wrist", "head_top", "left_hand_tip", "right_hand_tip")


def envelope_reach_m(anchor: str) -> float:
    """Radius of a sphere around ``anchor`` that holds every part of a large adult's body:
    the longest chain from the anchor out to the far hand tip (or the head top / hips)."""
    L = REACH_LENGTHS_M
    arm = L["upper_arm"] + L["forearm"] + L["hand"]
    from_shoulder = L["shoulders"] + arm                          # to the other hand tip
    chains = {
        "neck": max(L["shoulders"] / 2 + arm, L["torso"]),
        "left_shoulder": max(from_shoulder, L["torso"] + L["shoulders"] / 2),
        "right_shoulder": max(from_shoulder, L["torso"] + L["shoulders"] / 2),
        HIP_CENTRE: L["torso"] + L["shoulders"] / 2 + arm,
        "left_elbow": L["upper_arm"] + from_shoulder,
        "right_elbow": L["upper_arm"] + from_shoulder,
        "left_wrist": L["forearm"] + L["upper_arm"] + from_shoulder,
        "right_wrist": L["forearm"] + L["upper_arm"] + from_shoulder,
        "head_top": L["head"] + L["shoulders"] / 2 + arm,
        "left_hand_tip": arm + from_shoulder,
        "right_hand_tip": arm + from_shoulder,
    }
    return chains[anchor]


def envelope_anchor(person: PersonMap) -> str | None:
    """The most central mapped point (None when the map watches every segment)."""
    if not person.not_watched():
        return None
    have = set(person.point_names())
    if "left_hip" in have or "right_hip" in have:
        have.add(HIP_CENTRE)
    for a in ENVELOPE_ANCHORS:
        if a in have:
            return a
    return None


def point_positions(person: PersonMap, points_m: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Add the derived hip centre to a {point: (3,)} dict (base frame, metres)."""
    hips = [points_m[h] for h in ("left_hip", "right_hip") if h in points_m]
    out = dict(points_m)
    if hips:
        out[HIP_CENTRE] = sum(hips) / len(hips)
    return out
