"""Robot model: kinematic chain plus per-link collision geometry, immutable once loaded.

``load_robot_model()`` with no arguments returns the project's IRB-120 model
(``models/irb120/irb120.urdf``) whose collision geometry is the set of enclosing
capsules in ``models/irb120/collision.json``: every point of the ABB CAD surface lies
inside them, so a distance to the capsules is never larger than the distance to the
real robot.

Any other URDF can be loaded: its ``<collision>`` (or, with ``geometry_source="visual"``,
``<visual>``) elements become ``Primitive`` records (box, sphere, cylinder, mesh).
Meshes (STL, OBJ, DAE, PLY — anything trimesh reads) are resolved from ``package://``,
``file://``, absolute and relative filenames through a search path. With
``mesh_mode="reduced"`` every mesh is simplified to a guaranteed maximum deviation
(see ``cellguard.core.mesh_reduction``) and the deviation is recorded on the primitive so
the workspace can subtract it.

A tool or payload rigidly attached to a link (default ``flange``) is added with
``tool=`` (a ``ToolSpec``, a config dict, or a list of those).

Frames: ``Primitive.link_from_geometry`` maps the primitive's own frame to its link
frame. Capsules and cylinders are centred on the origin of their frame with their axis
along +z (URDF and fcl convention); boxes are centred; mesh vertices are given in the
primitive frame (scale already applied).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cellguard.core.geometry import (
    InvalidInput,
    MeshNotFound,
    ModelLoadError,
    UnknownName,
    readonly,
    transform_from_xyz_rpy,
    z_axis_frame,
)
from cellguard.core.kinematics import Chain
from cellguard.core.mesh_reduction import reduce_primitive

__all__ = [
    "PRIMITIVE_KINDS",
    "GEOMETRY_SOURCES",
    "MESH_MODES",
    "Primitive",
    "ToolSpec",
    "RobotModel",
    "default_urdf_path",
    "load_robot_model",
    "resolve_mesh_path",
]

PRIMITIVE_KINDS = ("capsule", "box", "sphere", "cylinder", "mesh")
GEOMETRY_SOURCES = ("collision", "visual")
MESH_MODES = ("full", "reduced")

# The repository's models/irb120; an installed wheel carries a copy in the package (setup.py).
# This file is cellguard/core/robot_model.py: parents[1] is the package, parents[3] the repository.
_HERE = Path(__file__).resolve()
_MODELS_DIR = next((d for d in (_HERE.parents[1] / "models" / "irb120", _HERE.parents[3] / "models" / "irb120")
                    if (d / "irb120.urdf").is_file()),
                   _HERE.parents[3] / "models" / "irb120")


def default_urdf_path() -> Path:
    """Path of the project's IRB-120 URDF (``models/irb120/irb120.urdf``)."""
    return _MODELS_DIR / "irb120.urdf"


@dataclass(frozen=True, eq=False)
class Primitive:
    """One piece of collision geometry rigidly attached to a link.

    Attributes:
        link: kinematic link the geometry moves with (a name in ``Chain.link_names``).
        kind: one of ``PRIMITIVE_KINDS``.
        link_from_geometry: shape (4, 4), pose of the primitive frame in the link frame.
        radius_m: capsule, sphere, cylinder radius (metres); 0 otherwise.
        length_m: capsule / cylinder axis length along +z, centred (metres). For a
            capsule this is the distance between the two sphere centres.
        size_m: box edge lengths (x, y, z), shape (3,), metres; zeros otherwise.
        vertices_m: mesh vertices in the primitive frame, shape (n, 3), metres.
        faces: mesh triangles, shape (m, 3), int64 indices into ``vertices_m``.
        body: name reported in distance results (the link name, or e.g. "tool").
        name: element name (URDF ``name=`` attribute or generated).
        source: mesh file the geometry came from ("" for primitives).
        deviation_m: for simplified meshes, an upper bound (metres) on the distance from
            any point of the original surface to this mesh; the workspace subtracts it so
            reported distances never exceed the distance to the original. 0 otherwise.
        faces_original: triangle count before simplification (= len(faces) if none).
        error_bound_m: for simplified meshes, the proven bound on how much smaller than the
            distance to the original a deviation-corrected distance can be. 0 otherwise.
    """

    link: str
    kind: str
    link_from_geometry: np.ndarray
    radius_m: float = 0.0
    length_m: float = 0.0
    size_m: np.ndarray = field(default_factory=lambda: readonly(np.zeros(3)))
    vertices_m: np.ndarray | None = None
    faces: np.ndarray | None = None
    body: str = ""
    name: str = ""
    source: str = ""
    deviation_m: float = 0.0
    faces_original: int = 0
    error_bound_m: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in PRIMITIVE_KINDS:
            raise InvalidInput("kind", f"unknown primitive kind {self.kind!r}; valid: {', '.join(PRIMITIVE_KINDS)}")
        object.__setattr__(self, "link_from_geometry", readonly(self.link_from_geometry))
        object.__setattr__(self, "size_m", readonly(self.size_m))
        if not self.body:
            object.__setattr__(self, "body", self.link)
        if self.kind == "mesh":
            if self.vertices_m is None or self.faces is None:
                raise InvalidInput("vertices_m", "mesh primitive needs vertices_m and faces")
            object.__setattr__(self, "vertices_m", readonly(self.vertices_m))
            object.__setattr__(self, "faces", readonly(self.faces, dtype=np.int64))
            if not self.faces_original:
                object.__setattr__(self, "faces_original", int(len(self.faces)))
        for name in ("radius_m", "length_m", "deviation_m", "error_bound_m"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v < 0:
                raise InvalidInput(name, f"must be finite and >= 0, got {v}")
            object.__setattr__(self, name, v)

    @classmethod
    def capsule(cls, link: str, a_in_link, b_in_link, radius_m: float, **kw) -> "Primitive":
        """Capsule = points within ``radius_m`` of the segment a-b (link frame, metres)."""
        a = np.asarray(a_in_link, dtype=float)
        b = np.asarray(b_in_link, dtype=float)
        return cls(
            link=link,
            kind="capsule",
            link_from_geometry=z_axis_frame(a, b),
            radius_m=float(radius_m),
            length_m=float(np.linalg.norm(b - a)),
            **kw,
        )

    def endpoints_in_link(self) -> tuple[np.ndarray, np.ndarray]:
        """Capsule/cylinder axis endpoints (a, b) in the link frame, each shape (3,), metres."""
        h = 0.5 * self.length_m
        t = self.link_from_geometry
        return t[:3, 3] - h * t[:3, 2], t[:3, 3] + h * t[:3, 2]

    def points_in_link(self) -> np.ndarray:
        """Points whose convex hull is, or encloses, the primitive (link frame), shape (n, 3).

        Mesh: its vertices. Box: 8 corners. Sphere/capsule/cylinder: axis endpoints (use
        ``radius_m`` in addition). Used for bounding volumes.
        """
        t = self.link_from_geometry
        if self.kind == "mesh":
            return self.vertices_m @ t[:3, :3].T + t[:3, 3]
        if self.kind == "box":
            h = 0.5 * self.size_m
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
            return corners @ t[:3, :3].T + t[:3, 3]
        a, b = self.endpoints_in_link()
        return np.stack([a, b])

    def to_trimesh(self):
        """A trimesh.Trimesh of the primitive in the link frame (for drawing and tests)."""
        import trimesh   # local: trimesh costs 0.5 s at import; only drawing and tests need it

        t = np.array(self.link_from_geometry)
        if self.kind == "mesh":
            m = trimesh.Trimesh(np.array(self.vertices_m), np.array(self.faces), process=False)
        elif self.kind == "box":
            m = trimesh.creation.box(extents=np.array(self.size_m))
        elif self.kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=3, radius=self.radius_m)
        elif self.kind == "cylinder":
            m = trimesh.creation.cylinder(radius=self.radius_m, height=self.length_m, sections=48)
        else:
            m = trimesh.creation.capsule(height=self.length_m, radius=self.radius_m, count=[48, 24])
        m.apply_transform(t)
        return m


@dataclass(frozen=True)
class ToolSpec:
    """A tool or payload rigidly attached to a robot link (configuration).

    Attributes:
        kind: one of ``PRIMITIVE_KINDS``.
        link: link it is attached to (default ``flange``).
        xyz_m, rpy_rad: pose of the tool geometry frame in the link frame.
        radius_m, length_m, size_m: primitive parameters (metres), see ``Primitive``.
            For a capsule, ``length_m`` is the distance between sphere centres along +z.
        mesh_path: mesh file (kind ``mesh``), resolved through the search path.
        scale: mesh scale factor(s) applied to the file's units (e.g. 0.001 for mm).
        name: body name reported in distance results.
    """

    kind: str
    link: str = "flange"
    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius_m: float = 0.0
    length_m: float = 0.0
    size_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mesh_path: str = ""
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    name: str = "tool"

    _FIELDS = ("kind", "link", "xyz_m", "rpy_rad", "radius_m", "length_m", "size_m", "mesh_path", "scale", "name")

    @classmethod
    def from_dict(cls, d: Mapping, *, field_prefix: str = "tool") -> "ToolSpec":
        """Build from a config mapping with the attribute names above as keys."""
        unknown = sorted(set(d) - set(cls._FIELDS))
        if unknown:
            raise InvalidInput(f"{field_prefix}.{unknown[0]}", f"unknown key; valid: {', '.join(cls._FIELDS)}")
        if "kind" not in d:
            raise InvalidInput(f"{field_prefix}.kind", f"required; valid: {', '.join(PRIMITIVE_KINDS)}")
        kw = dict(d)
        for key in ("xyz_m", "rpy_rad", "size_m"):
            if key in kw:
                kw[key] = _vec3(kw[key], f"{field_prefix}.{key}")
        if "scale" in kw:
            s = kw["scale"]
            kw["scale"] = (float(s),) * 3 if np.isscalar(s) else _vec3(s, f"{field_prefix}.scale")
        for key in ("radius_m", "length_m"):
            if key in kw:
                kw[key] = float(kw[key])
        return cls(**kw)


def _vec3(v, field_name: str) -> tuple[float, float, float]:
    arr = np.asarray(v, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise InvalidInput(field_name, f"expected 3 finite numbers, got {v!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True, eq=False)
class RobotModel:
    """Kinematic chain plus collision geometry. Immutable.

    Attributes:
        chain: forward kinematics.
        primitives: all collision geometry, including the tool.
        urdf_path: the URDF the model was loaded from.
        geometry_source: "capsules" (the project sidecar), "collision" or "visual".
        mesh_mode: "full" or "reduced".
        max_deviation_m: requested simplification bound (reduced mode), else 0.
    """

    chain: Chain
    primitives: tuple[Primitive, ...]
    urdf_path: Path | None = None
    geometry_source: str = "collision"
    mesh_mode: str = "full"
    max_deviation_m: float = 0.0

    @property
    def link_names(self) -> tuple[str, ...]:
        return self.chain.link_names

    @property
    def body_names(self) -> tuple[str, ...]:
        """Distinct ``Primitive.body`` names, in link order then tool."""
        seen: dict[str, None] = {}
        for p in self.primitives:
            seen.setdefault(p.body, None)
        return tuple(seen)

    def primitives_of(self, body: str) -> tuple[Primitive, ...]:
        """Primitives of one body (link name or tool name); UnknownName lists valid bodies."""
        out = tuple(p for p in self.primitives if p.body == body)
        if not out:
            raise UnknownName("body", body, self.body_names)
        return out

    def face_counts(self) -> dict[str, tuple[int, int]]:
        """Per body: (triangles before simplification, triangles now), meshes only."""
        out: dict[str, tuple[int, int]] = {}
        for p in self.primitives:
            if p.kind == "mesh":
                before, after = out.get(p.body, (0, 0))
                out[p.body] = (before + p.faces_original, after + len(p.faces))
        return out


# --------------------------------------------------------------------------- loading
def load_robot_model(
    urdf_path: str | Path | None = None,
    *,
    tool: ToolSpec | Mapping | Sequence[ToolSpec | Mapping] | None = None,
    mesh_search_path: Iterable[str | Path] = (),
    geometry_source: str = "collision",
    mesh_mode: str = "full",
    max_deviation_m: float = 0.00075,
    cache_dir: str | Path | None = None,
    use_capsule_sidecar: bool = True,
) -> RobotModel:
    """Load a robot model.

    Args:
        urdf_path: URDF file; default ``models/irb120/irb120.urdf``.
        tool: tool/payload geometry attached to a link (``ToolSpec``, config dict, or list).
        mesh_search_path: directories searched for ``package://`` and relative mesh
            filenames (after the URDF's own directory and its ancestors).
        geometry_source: "collision" (URDF ``<collision>``) or "visual" (``<visual>``).
        mesh_mode: "full" (meshes as loaded) or "reduced" (simplified with a guaranteed
            deviation bound, cached on disk).
        max_deviation_m: simplification bound for ``mesh_mode="reduced"``, metres.
        cache_dir: where reduced meshes are cached (default ``$CELLGUARD_CACHE`` or
            ``~/.cache/cellguard``).
        use_capsule_sidecar: if a ``collision.json`` sits next to the URDF and
            ``geometry_source == "collision"``, use its exact capsules instead of the
            URDF's cylinder+sphere approximation of them.

    Raises:
        ModelLoadError: unreadable URDF or mesh; MeshNotFound names the link and every
            path tried. InvalidInput: bad option values (message lists valid options).
    """
    if geometry_source not in GEOMETRY_SOURCES:
        raise InvalidInput("geometry_source", f"got {geometry_source!r}; valid: {', '.join(GEOMETRY_SOURCES)}")
    if mesh_mode not in MESH_MODES:
        raise InvalidInput("mesh_mode", f"got {mesh_mode!r}; valid: {', '.join(MESH_MODES)}")
    if not (np.isfinite(max_deviation_m) and max_deviation_m > 0):
        raise InvalidInput("max_deviation_m", f"must be finite and > 0, got {max_deviation_m}")
    path = Path(urdf_path) if urdf_path is not None else default_urdf_path()
    path = path.resolve()
    import yourdfpy   # local: yourdfpy (with trimesh) costs 0.57 s; importers such as probe --help need none

    if not path.is_file():
        raise ModelLoadError(f"urdf_path: file not found: {path}")
    try:
        urdf = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False, load_collision_meshes=False)
    except Exception as exc:
        raise ModelLoadError(f"urdf_path: cannot parse {path}: {exc}") from exc
    chain = Chain.from_yourdfpy(urdf)
    search = [Path(p) for p in mesh_search_path]

    sidecar = path.parent / "collision.json"
    primitives: list[Primitive] = []
    source_used = geometry_source
    if use_capsule_sidecar and geometry_source == "collision" and sidecar.is_file():
        primitives.extend(_capsules_from_sidecar(sidecar, chain))
        source_used = "capsules"
    else:
        for link in urdf.robot.links:
            elements = link.collisions if geometry_source == "collision" else link.visuals
            for k, el in enumerate(elements or ()):
                primitives.append(_primitive_from_element(link.name, k, el, path, search))

    for spec in _as_tool_specs(tool):
        primitives.append(_primitive_from_tool(spec, chain, path, search))

    if mesh_mode == "reduced":
        primitives = [
            reduce_primitive(p, max_deviation_m=max_deviation_m, cache_dir=cache_dir) if p.kind == "mesh" else p
            for p in primitives
        ]
    # Link order, then insertion order (tool last).
    order = {n: i for i, n in enumerate(chain.link_names)}
    primitives.sort(key=lambda p: (p.body != p.link, order[p.link]))
    return RobotModel(
        chain=chain,
        primitives=tuple(primitives),
        urdf_path=path,
        geometry_source=source_used,
        mesh_mode=mesh_mode,
        max_deviation_m=float(max_deviation_m) if mesh_mode == "reduced" else 0.0,
    )


def _capsules_from_sidecar(sidecar: Path, chain: Chain) -> list[Primitive]:
    try:
        doc = json.loads(sidecar.read_text())
        links = doc["links"]
    except (OSError, ValueError, KeyError) as exc:
        raise ModelLoadError(f"{sidecar}: cannot read capsule sidecar: {exc}") from exc
    out = []
    for link, caps in links.items():
        chain.link_index(link)  # UnknownName if the sidecar does not match the URDF
        for i, c in enumerate(caps):
            out.append(
                Primitive.capsule(link, c["a"], c["b"], c["radius_m"], name=f"{link}/capsule_{i}", source=str(sidecar))
            )
    return out


def _as_tool_specs(tool) -> list[ToolSpec]:
    if tool is None:
        return []
    if isinstance(tool, (ToolSpec, Mapping)):
        tool = [tool]
    specs = []
    for i, t in enumerate(tool):
        specs.append(t if isinstance(t, ToolSpec) else ToolSpec.from_dict(t, field_prefix=f"tool[{i}]"))
    return specs


def _primitive_from_tool(spec: ToolSpec, chain: Chain, urdf_path: Path, search: list[Path]) -> Primitive:
    if spec.kind not in PRIMITIVE_KINDS:
        raise InvalidInput("tool.kind", f"got {spec.kind!r}; valid: {', '.join(PRIMITIVE_KINDS)}")
    if spec.link not in chain.link_names:
        raise UnknownName("tool link", spec.link, chain.link_names)
    origin = transform_from_xyz_rpy(spec.xyz_m, spec.rpy_rad)
    common = dict(link=spec.link, body=spec.name, name=spec.name, link_from_geometry=origin)
    if spec.kind in ("sphere", "capsule", "cylinder"):
        if not spec.radius_m > 0:
            raise InvalidInput("tool.radius_m", f"must be > 0 for a {spec.kind}, got {spec.radius_m}")
    if spec.kind in ("capsule", "cylinder") and not spec.length_m >= 0:
        raise InvalidInput("tool.length_m", f"must be >= 0, got {spec.length_m}")
    if spec.kind == "sphere":
        return Primitive(kind="sphere", radius_m=spec.radius_m, **common)
    if spec.kind in ("capsule", "cylinder"):
        return Primitive(kind=spec.kind, radius_m=spec.radius_m, length_m=spec.length_m, **common)
    if spec.kind == "box":
        if not all(s > 0 for s in spec.size_m):
            raise InvalidInput("tool.size_m", f"all three edges must be > 0, got {spec.size_m}")
        return Primitive(kind="box", size_m=np.array(spec.size_m), **common)
    if not spec.mesh_path:
        raise InvalidInput("tool.mesh_path", "required for kind 'mesh'")
    file = resolve_mesh_path(spec.mesh_path, link=spec.name, urdf_path=urdf_path, search_path=search)
    verts, faces = _load_mesh(file, spec.name, np.array(spec.scale))
    return Primitive(kind="mesh", vertices_m=verts, faces=faces, source=str(file), **common)


def _primitive_from_element(link: str, k: int, el, urdf_path: Path, search: list[Path]) -> Primitive:
    g = el.geometry
    origin = np.asarray(el.origin, dtype=float) if el.origin is not None else np.eye(4)
    name = el.name or f"{link}/{k}"
    common = dict(link=link, name=name, link_from_geometry=origin)
    if g.box is not None:
        return Primitive(kind="box", size_m=np.asarray(g.box.size, dtype=float), **common)
    if g.sphere is not None:
        return Primitive(kind="sphere", radius_m=float(g.sphere.radius), **common)
    if g.cylinder is not None:
        return Primitive(kind="cylinder", radius_m=float(g.cylinder.radius), length_m=float(g.cylinder.length), **common)
    if g.mesh is not None:
        file = resolve_mesh_path(g.mesh.filename, link=link, urdf_path=urdf_path, search_path=search)
        scale = np.ones(3) if g.mesh.scale is None else np.broadcast_to(np.asarray(g.mesh.scale, dtype=float), (3,))
        verts, faces = _load_mesh(file, link, scale)
        return Primitive(kind="mesh", vertices_m=verts, faces=faces, source=str(file), **common)
    raise ModelLoadError(f"link {link!r}: geometry element {k} has no box, sphere, cylinder or mesh")


def resolve_mesh_path(filename: str, *, link: str, urdf_path: Path | None, search_path: Sequence[Path] = ()) -> Path:
    """Resolve a URDF mesh filename to an existing file.

    ``package://PKG/REL``: tried as ``D/PKG/REL`` and (if D is the package itself, i.e.
    named PKG or holding a package.xml naming PKG) ``D/REL`` for D in: the URDF's
    directory and its ancestors, then ``search_path``, then ``$ROS_PACKAGE_PATH``.
    ``file://ABS`` and absolute paths are used as they are. Relative paths are tried
    against the URDF's directory, then each search-path directory.

    Raises:
        MeshNotFound: naming the link, the filename and every path tried.
    """
    tried: list[Path] = []
    bases: list[Path] = []
    if urdf_path is not None:
        bases.extend([urdf_path.parent, *urdf_path.parent.parents])
    bases.extend(search_path)
    bases.extend(Path(p) for p in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if p)

    def attempt(p: Path) -> Path | None:
        tried.append(p)
        return p if p.is_file() else None

    if filename.startswith("package://"):
        rest = filename[len("package://") :]
        pkg, _, rel = rest.partition("/")
        for d in bases:
            if (hit := attempt(d / pkg / rel)) is not None:
                return hit
            if d.name == pkg or _package_name(d) == pkg:
                if (hit := attempt(d / rel)) is not None:
                    return hit
        raise MeshNotFound(link, filename, tried)
    if filename.startswith("file://"):
        filename = filename[len("file://") :]
    p = Path(filename)
    if p.is_absolute():
        if (hit := attempt(p)) is not None:
            return hit
        raise MeshNotFound(link, filename, tried)
    rel_bases = ([urdf_path.parent] if urdf_path is not None else []) + list(search_path)
    for d in rel_bases:
        if (hit := attempt(d / p)) is not None:
            return hit
    raise MeshNotFound(link, filename, tried)


def _package_name(d: Path) -> str | None:
    xml = d / "package.xml"
    if not xml.is_file():
        return None
    try:
        m = re.search(r"<name>\s*([^<\s]+)\s*</name>", xml.read_text(errors="replace"))
        return m.group(1) if m else None
    except OSError:
        return None


def _load_mesh(file: Path, link: str, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Load a mesh file as one triangle soup (scene geometry flattened with its transforms)."""
    import trimesh   # local: trimesh costs 0.5 s at import; only mesh files need it

    try:
        loaded = trimesh.load(str(file), force="mesh", process=False)
    except Exception as exc:
        raise ModelLoadError(f"link {link!r}: cannot read mesh {file}: {exc}") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ModelLoadError(f"link {link!r}: mesh {file} has no triangles")
    verts = np.asarray(loaded.vertices, dtype=float) * np.asarray(scale, dtype=float)
    faces = np.asarray(loaded.faces, dtype=np.int64)
    # Merge duplicate vertices (STL stores them per triangle; CAD exports differ in the
    # last bits): vertices within the same 10 nm cell become one (the first one's
    # coordinates are kept), which closes the cracks that would otherwise split the mesh.
    key = np.round(verts / 1e-8).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    uniq = verts[first]
    faces = inverse.reshape(-1)[faces]
    # Drop triangles that collapsed to a line or point and exact duplicates (no area, no
    # change to the surface; they upset the simplifier).
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces = faces[keep]
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    faces = faces[np.sort(first)]
    used, inverse = np.unique(faces.reshape(-1), return_inverse=True)
    return uniq[used], inverse.reshape(-1, 3)
