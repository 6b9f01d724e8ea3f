"""Scenes from mesh files (anything trimesh reads) and the ``--scene lab|PATH`` switch."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import trimesh

from scenes import SceneError
from scenes.lab import laboratory
from scenes.scene import Scene

log = logging.getLogger(__name__)

LAB_NAMES = ("lab", "laboratory")


def load_mesh(path: str | Path, reflectance: float = 0.5) -> Scene:
    """A scene from a mesh file, every face with the same reflectance.

    Parameters
    ----------
    path : str or Path
        Any file trimesh reads (OBJ, PLY, STL, GLB/GLTF, OFF, ...). The mesh must be in metres in
        the robot base frame (z up, the robot base at the origin). A file holding a scene graph
        (GLB, multi-object OBJ) is flattened: every mesh node with its transform, concatenated.
    reflectance : float
        Remission in [0, 1] given to every face (0.5 by default, between wood and white plaster).

    Raises
    ------
    SceneError
        Naming the file, when it does not exist, cannot be parsed, holds no triangles or has
        non-finite vertices, or when ``reflectance`` is outside [0, 1].
    """
    p = Path(path)
    if not np.isfinite(reflectance) or not 0.0 <= float(reflectance) <= 1.0:
        raise SceneError(f"mesh file {p}: reflectance {reflectance} is outside [0, 1]")
    if not p.exists():
        raise SceneError(f"mesh file {p}: no such file")
    if not p.is_file():
        raise SceneError(f"mesh file {p}: is not a file")
    try:
        loaded = trimesh.load(str(p), force="scene")
    except Exception as e:  # trimesh raises many kinds (ValueError, KeyError, struct.error, ...)
        raise SceneError(f"mesh file {p}: trimesh cannot read it ({type(e).__name__}: {e})") from None
    try:
        # dump() applies each node's transform; keep only triangle meshes (not paths or points)
        parts = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    except Exception as e:
        raise SceneError(f"mesh file {p}: cannot flatten its scene graph ({type(e).__name__}: {e})") from None
    if not parts:
        raise SceneError(f"mesh file {p}: holds no triangles")
    mesh = parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)
    mesh = trimesh.Trimesh(
        vertices=np.asarray(mesh.vertices, dtype=np.float64),
        faces=np.asarray(mesh.faces, dtype=np.int64),
        process=False,
    )
    if not np.all(np.isfinite(mesh.vertices)):
        raise SceneError(f"mesh file {p}: has NaN or infinite vertices")
    log.info("mesh file %s: %d triangles in %d part(s)", p, len(mesh.faces), len(parts))
    return Scene(mesh=mesh, reflectance=np.full(len(mesh.faces), float(reflectance)), name=p.name)


def load_scene(spec: str | Path, seed: int = 0) -> Scene:
    """The scene named by ``spec``: ``"lab"`` (or ``"laboratory"``) for :func:`laboratory(seed)`,
    anything else a mesh file path for :func:`load_mesh`.

    Raises
    ------
    SceneError
        When ``spec`` is neither ``"lab"`` nor a readable mesh file.
    """
    if isinstance(spec, str) and spec.strip().lower() in LAB_NAMES:
        return laboratory(seed)
    p = Path(spec)
    if not p.exists():
        raise SceneError(f"scene {str(spec)!r}: neither 'lab' nor an existing mesh file")
    return load_mesh(p)
