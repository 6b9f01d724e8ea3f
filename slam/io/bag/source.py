"""What a path given to the reader is: a ROS1 bag, a ROS2 bag (folder, .db3, .mcap) or a dataset folder."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from slam.errors import InputError
from slam.io.files import open_input

_MAGIC_ROS1 = b"#ROSBAG V"
_MAGIC_SQLITE = b"SQLite format 3\x00"
_MAGIC_MCAP = b"\x89MCAP"
_SUFFIX_KIND = {".bag": "ros1", ".db3": "ros2-sqlite3", ".mcap": "ros2-mcap"}


@dataclass
class Source:
    """input : the path given; bag : the bag file or ROS2 folder; kind : ros1 | ros2-sqlite3 |
    ros2-mcap | ros2-dir; dataset, dataset_json : a dataset folder's dataset.json and its path."""

    input: Path
    bag: Path
    kind: str
    dataset: dict | None = None
    dataset_json: Path | None = None


def _sniff(p: Path) -> str:
    with open_input(p, "a bag") as f:
        head = f.read(16)
    if head.startswith(_MAGIC_ROS1):
        return "ros1"
    if head.startswith(_MAGIC_SQLITE):
        return "ros2-sqlite3"
    if head.startswith(_MAGIC_MCAP):
        return "ros2-mcap"
    return "unknown"


def _resolve_folder(path: Path) -> Source:
    from slam.io.outdir import read_json

    if (path / "dataset.json").exists():
        ds = read_json(path / "dataset.json")
        if not isinstance(ds, dict):
            raise InputError(f"{path / 'dataset.json'}: expected a JSON object")
        bag = path / "recording.bag"
        if not bag.exists():
            raise InputError(f"{path}: dataset folder without recording.bag")
        src = resolve(bag)
        src.input, src.dataset, src.dataset_json = path, ds, path / "dataset.json"
        return src
    if (path / "metadata.yaml").exists():
        return Source(path, path, "ros2-dir")
    if (path / "recording.bag").exists():
        src = resolve(path / "recording.bag")
        src.input = path
        return src
    raise InputError(
        f"{path}: folder is neither a dataset (recording.bag + dataset.json) nor a ROS2 bag (metadata.yaml)"
    )


def resolve(path: Path) -> Source:
    """The :class:`Source` of ``path``; the content decides the kind, and the name must agree with it."""
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.is_dir():
        return _resolve_folder(path)
    kind = _sniff(path)
    want = _SUFFIX_KIND.get(path.suffix.lower())
    if kind == "unknown":
        if path.stat().st_size == 0:
            raise InputError(f"{path}: empty file, not a bag")
        raise InputError(
            f"{path}: not a bag (expected a ROS1 .bag, a ROS2 .db3 or .mcap file, a ROS2 bag folder or a dataset folder)"
        )
    if want != kind:
        ext = {v: k for k, v in _SUFFIX_KIND.items()}[kind]
        raise InputError(
            f"{path}: the content is a {kind} bag but the name ends in {path.suffix!r}; rename it to *{ext}"
        )
    return Source(path, path, kind)


def size_bytes(p: Path) -> int:
    """Bytes of a bag file, or of the files of a ROS2 bag folder."""
    if p.is_dir():
        return sum(f.stat().st_size for f in p.iterdir() if f.is_file())
    return p.stat().st_size
