"""The render profile: how the simulator draws camera images, identical in collection and evaluation.

A policy trained on images rendered one way and evaluated on images rendered another sees
a distribution shift it was never trained for, so the profile is a single value object that
both `collect` and closed-loop evaluation hand to `SimEnv`, and `env_args()` records it in
every demo file.

What the fast profile changes, and why; what each change buys under Mesa llvmpipe (software
EGL) is in docs/performance.md (benchmarks/sim_speed.py for current numbers):

- planar reflections off: MuJoCo draws the whole scene a second time, mirrored, for every
  reflective plane (robosuite's floor has reflectance 0.01, invisible at 64 px), which
  multiplies the frame time several-fold under llvmpipe;
- multisampling off: the offscreen buffer defaults to 4x MSAA, resolved on the CPU;
- visual-only meshes simplified (see meshes.py) to `max_mesh_faces` triangles each: cost
  follows the triangle count, and the Panda visuals hold ~168k faces, far more than a 64 px
  camera resolves (the default budget is 1000 faces per mesh).

Collision geometry, physics and textured meshes (their UV maps would not survive the
decimation) are never touched, so the dynamics are those of stock robosuite.
"""

from __future__ import annotations

import os
import sys
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from acot.sim.meshes import SUPPORTED_SUFFIXES, simplified_mesh

GL_BACKENDS = ("egl", "osmesa", "glfw")


def default_mesh_cache_dir() -> Path:
    """~/.cache/acot/meshes, or $XDG_CACHE_HOME/acot/meshes."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "acot" / "meshes"


@dataclass(frozen=True)
class RenderProfile:
    """Camera resolution and renderer settings.

    Attributes:
        image_height, image_width: camera resolution in pixels (every camera).
        gl_backend: MUJOCO_GL value; "egl" renders headless (with Mesa llvmpipe on a CPU box).
        reflections: keep MuJoCo's planar reflection pass.
        multisamples: MSAA samples of the offscreen buffer (MuJoCo's default is 4).
        max_mesh_faces: face budget per visual-only mesh; None leaves meshes as shipped.
        mesh_cache_dir: where simplified meshes are cached; None = default_mesh_cache_dir().
    """

    image_height: int = 64
    image_width: int = 64
    gl_backend: str = "egl"
    reflections: bool = False
    multisamples: int = 0
    max_mesh_faces: int | None = 1000
    mesh_cache_dir: Path | None = None

    def __post_init__(self) -> None:
        for name in ("image_height", "image_width"):
            value = getattr(self, name)
            if not 8 <= value <= 2048:
                raise ValueError(f"RenderProfile.{name}={value}: use a camera size in [8, 2048] pixels")
        if self.gl_backend not in GL_BACKENDS:
            raise ValueError(f"RenderProfile.gl_backend={self.gl_backend!r}: choose one of {GL_BACKENDS}")
        if self.multisamples < 0:
            raise ValueError(
                f"RenderProfile.multisamples={self.multisamples}: use 0 (off) or a positive count"
            )
        if self.max_mesh_faces is not None and self.max_mesh_faces < 50:
            raise ValueError(
                f"RenderProfile.max_mesh_faces={self.max_mesh_faces}: meshes lose their shape below ~50 "
                "faces; use >= 50, or None to keep the original meshes"
            )
        if self.mesh_cache_dir is not None:
            object.__setattr__(self, "mesh_cache_dir", Path(self.mesh_cache_dir))

    @classmethod
    def robosuite_default(cls, image_height: int = 64, image_width: int = 64) -> RenderProfile:
        """Stock robosuite rendering (reflections, 4x MSAA, full meshes): the slow reference."""
        return cls(image_height, image_width, reflections=True, multisamples=4, max_mesh_faces=None)

    @property
    def cache_dir(self) -> Path:
        return self.mesh_cache_dir if self.mesh_cache_dir is not None else default_mesh_cache_dir()

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form, for env metadata (the cache location is not part of the look)."""
        d = asdict(self)
        d.pop("mesh_cache_dir")
        return d


def configure_gl_backend(profile: RenderProfile) -> None:
    """Points MuJoCo at the profile's GL backend; must run before robosuite is first imported.

    robosuite reads MUJOCO_GL once, at import, so a process that already imported it with a
    different backend cannot switch any more.
    """
    current = os.environ.get("MUJOCO_GL")
    if "robosuite" in sys.modules and current != profile.gl_backend:
        raise ValueError(
            f"robosuite was imported with MUJOCO_GL={current!r} but the render profile wants "
            f"{profile.gl_backend!r}: set MUJOCO_GL={profile.gl_backend} before importing robosuite"
        )
    os.environ["MUJOCO_GL"] = profile.gl_backend


# -----------------------------------------------------------------------------
# MJCF rewriting (installed as a robosuite xml processor)


def apply_render_profile(xml: str, profile: RenderProfile) -> str:
    """Rewrites a robosuite MJCF string so that MuJoCo renders it as the profile says."""
    root = ET.fromstring(xml)
    if not profile.reflections:
        for material in root.iter("material"):
            if "reflectance" in material.attrib:
                material.set("reflectance", "0")
    visual = root.find("visual")
    if visual is None:
        visual = ET.SubElement(root, "visual")
    quality = visual.find("quality")
    if quality is None:
        quality = ET.SubElement(visual, "quality")
    quality.set("offsamples", str(profile.multisamples))
    if profile.max_mesh_faces is not None:
        for mesh in _visual_only_meshes(root):
            mesh.set(
                "file",
                str(simplified_mesh(Path(mesh.get("file")), profile.max_mesh_faces, profile.cache_dir)),
            )
    return ET.tostring(root, encoding="unicode")


def _visual_only_meshes(root: ET.Element) -> list[ET.Element]:
    """Mesh assets that only collision-free, untextured geoms use (safe to decimate).

    A geom collides unless both contype and conaffinity are 0; a geom without explicit
    values may inherit colliding defaults, so it keeps its mesh intact.
    """
    textured = {m.get("name") for m in root.iter("material") if m.get("texture") is not None}
    usage: dict[str, bool] = {}  # mesh name -> every user is visual-only and untextured
    for geom in root.iter("geom"):
        name = geom.get("mesh")
        if name is None:
            continue
        visual_only = (
            geom.get("contype") == "0"
            and geom.get("conaffinity") == "0"
            and geom.get("material") not in textured
        )
        usage[name] = usage.get(name, True) and visual_only
    return [
        mesh
        for mesh in root.iter("mesh")
        if usage.get(mesh.get("name"), False)
        and mesh.get("file") is not None
        and Path(mesh.get("file")).suffix.lower() in SUPPORTED_SUFFIXES
    ]
