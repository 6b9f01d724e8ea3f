"""Scene meshes with per-face reflectance: the procedural laboratory and user mesh files."""


class SceneError(ValueError):
    """A scene cannot be built or loaded; the message names the file and the reason."""


from scenes.lab import CLEAR_RADIUS_M, CLEAR_Z_RANGE_M, LABEL_NAMES, laboratory  # noqa: E402  (after SceneError, which they import)
from scenes.loading import load_mesh, load_scene  # noqa: E402
from scenes.scene import REMISSION, Scene  # noqa: E402

__all__ = [
    "SceneError",
    "Scene",
    "REMISSION",
    "laboratory",
    "load_mesh",
    "load_scene",
    "CLEAR_RADIUS_M",
    "CLEAR_Z_RANGE_M",
    "LABEL_NAMES",
]
