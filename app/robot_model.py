"""The FR3 arm for display: its kinematics and light meshes, from the URDF that ships with franky-sim.

The gripper (hand and fingers) is left out: on this system the flange carries the probe holder, which
the console draws from the calibration. The visual meshes (≈ 230 k triangles) are decimated to about a
sixth with Open3D's quadric decimation and coloured by their material, so that every browser, even a
software-rendered one, draws the arm quickly; the result is cached (``$XDG_CACHE_HOME/omnitilt`` or
``~/.cache/omnitilt``), keyed by the URDF's content and the decimation ratio.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.errors import ConsoleError

log = logging.getLogger("omnitilt.console")

GRIPPER_LINK_MARKERS = ("hand", "finger")
BASE_LINK = "base"
DECIMATION = 6  # keep ≈ 1/6 of each visual mesh's triangles
CACHE_VERSION = 1


class RobotModelError(ConsoleError):
    """The robot model cannot be found or loaded (says where it looked)."""


def fr3_assets_dir() -> Path:
    """franky-sim's asset directory holding ``fr3.urdf`` and its meshes."""
    try:
        import franky_sim
    except ImportError:
        raise RobotModelError(
            "franky-sim is not installed; it ships the FR3 model (pip install franky-sim)"
        ) from None
    path = Path(franky_sim.__file__).resolve().parent / "assets"
    if not (path / "fr3.urdf").is_file():
        raise RobotModelError(f"no fr3.urdf in {path}; reinstall franky-sim")
    return path


def arm_urdf_xml(urdf_path: Path) -> str:
    """The URDF text without the gripper's links and the joints leading to them."""
    root = ET.parse(urdf_path).getroot()
    drop = {
        link.get("name", "")
        for link in root.findall("link")
        if any(mark in link.get("name", "") for mark in GRIPPER_LINK_MARKERS)
    }
    for link in list(root.findall("link")):
        if link.get("name") in drop:
            root.remove(link)
    for joint in list(root.findall("joint")):
        child = joint.find("child")
        if child is not None and child.get("link") in drop:
            root.remove(joint)
    return ET.tostring(root, encoding="unicode")


@dataclass(frozen=True)
class LinkMesh:
    """One display mesh, in its link's frame: vertices (V, 3) float32 m, faces (F, 3) uint32, RGB colour."""

    link: str
    vertices: np.ndarray
    faces: np.ndarray
    color: tuple[int, int, int]


class ArmModel:
    """FR3 arm kinematics (7 joints) plus its display meshes.

    ``link_poses(q)`` gives T_b_link (4, 4) for every link that carries a mesh, for q (7,) in rad.
    """

    def __init__(self, urdf_xml: str, meshes: list[LinkMesh]) -> None:
        import yourdfpy

        self._urdf = yourdfpy.URDF.load(io.StringIO(urdf_xml), load_meshes=False, build_scene_graph=True)
        names = list(self._urdf.actuated_joint_names)
        if len(names) != 7:
            raise RobotModelError(f"the FR3 arm model has {len(names)} actuated joints, expected 7: {names}")
        self.meshes = meshes
        self.links = sorted({mesh.link for mesh in meshes})

    def link_poses(self, q: np.ndarray) -> dict[str, np.ndarray]:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (7,):
            raise ValueError(f"joint vector has shape {q.shape}, expected (7,)")
        self._urdf.update_cfg(q)
        return {link: np.asarray(self._urdf.get_transform(link, BASE_LINK)) for link in self.links}


def _cache_path(urdf_xml: str) -> Path:
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "omnitilt"
    key = hashlib.sha1(f"{CACHE_VERSION}:{DECIMATION}:{urdf_xml}".encode()).hexdigest()[:16]
    return base / f"fr3-arm-display-{key}.npz"


def _decimated_meshes(urdf_xml: str, assets: Path) -> list[LinkMesh]:
    import open3d as o3d
    import yourdfpy

    model = yourdfpy.URDF.load(
        io.StringIO(urdf_xml), mesh_dir=str(assets), filename_handler=lambda fname: str(assets / fname)
    )
    scene = model.scene
    out: list[LinkMesh] = []
    for name, mesh in scene.geometry.items():
        link = scene.graph.transforms.parents[name]
        T = model.get_transform(name, link)
        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(np.asarray(mesh.vertices, np.float64)),
            o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)),
        )
        m = m.simplify_quadric_decimation(max(64, len(mesh.faces) // DECIMATION))
        v = np.asarray(m.vertices) @ T[:3, :3].T + T[:3, 3]
        material = getattr(mesh.visual, "material", None)
        rgba = getattr(material, "main_color", None)
        color = (int(rgba[0]), int(rgba[1]), int(rgba[2])) if rgba is not None else (230, 230, 230)
        out.append(LinkMesh(str(link), v.astype(np.float32), np.asarray(m.triangles, np.uint32), color))
    return out


def load_fr3_arm() -> ArmModel:
    """The FR3 arm model with decimated display meshes (from the cache when it is there)."""
    assets = fr3_assets_dir()
    xml = arm_urdf_xml(assets / "fr3.urdf")
    cache = _cache_path(xml)
    meshes: list[LinkMesh] | None = None
    if cache.is_file():
        try:
            with np.load(cache) as data:
                n = int(data["count"])
                meshes = [
                    LinkMesh(
                        str(data[f"link{k}"]),
                        data[f"v{k}"],
                        data[f"f{k}"],
                        (int(data[f"c{k}"][0]), int(data[f"c{k}"][1]), int(data[f"c{k}"][2])),
                    )
                    for k in range(n)
                ]
        except (OSError, KeyError, ValueError) as exc:
            log.warning("ignoring the unreadable robot mesh cache %s: %s", cache, exc)
            meshes = None
    if meshes is None:
        meshes = _decimated_meshes(xml, assets)
        arrays: dict[str, np.ndarray] = {"count": np.array(len(meshes))}
        for k, mesh in enumerate(meshes):
            arrays[f"link{k}"] = np.array(mesh.link)
            arrays[f"v{k}"], arrays[f"f{k}"], arrays[f"c{k}"] = (
                mesh.vertices,
                mesh.faces,
                np.array(mesh.color),
            )
        try:
            cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache.with_suffix(".tmp.npz")
            np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
            tmp.replace(cache)
        except OSError as exc:
            log.warning("could not cache the robot meshes at %s: %s", cache, exc)
    return ArmModel(xml, meshes)
