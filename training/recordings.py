"""Recorded trajectories from standard files, frame-aligned: what `python -m training fit` reads.

Two formats, both into one `Recording` (every frame of every episode back to back):

- ManiSkill's trajectory format, the ``.h5`` + ``.json`` pair that
  ``mani_skill.utils.wrappers.RecordEpisode`` writes: groups ``traj_<i>`` with ``obs`` (T + 1
  frames), ``actions`` (T) and per-step labels such as ``fail`` (T, the label after step t, so
  of frame t + 1). Cameras default to every ``obs/sensor_data/<camera>/rgb``, the state to
  ``obs/agent/qpos`` and ``obs/agent/qvel`` (the velocities where the file has them: a
  position-offset controller run at another rate moves the arm about as far a step, and shows
  it mostly in how fast the joints still move at the frame).
- LeRobot datasets (a local folder: ``meta/info.json`` and ``data/**/*.parquet``), read from the
  on-disk format directly: the ``lerobot`` library pins its own torch (installing it would
  replace this one), and the files are plain parquet. Image features stored in the parquet
  files (PNG or JPEG bytes) are read; video features need PyAV (``pip install av``).

Frame conventions (the Franka data's, training/franka_data.py): ``action[k]`` is the action taken
at frame k (zero on an episode's last frame), ``fail[k]`` is the failure label of frame k.
Malformed files raise `RecordingError` naming the file, the episode and the key.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm


class RecordingError(ValueError):
    """A trajectory file that cannot be read as asked (what is wrong, where, what is there)."""


@dataclass
class Recording:
    """Every frame of a set of episodes, back to back."""

    cameras: dict[str, np.ndarray]
    """name -> uint8 [M, H, W, 3]"""
    state: np.ndarray
    """float32 [M, P]"""
    action: np.ndarray
    """float32 [M, A]"""
    fail: np.ndarray
    """bool [M]"""
    episode_frames: np.ndarray
    """int [N]"""
    distance: np.ndarray | None = None
    """float32 [M]: a privileged signed distance to failure per frame, if the file has one."""
    privileged: np.ndarray | None = None
    """float32 [M, K]: privileged training targets, if the file has them."""
    source: str = ""
    episode_ids: list[str] = field(default_factory=list)
    state_keys: tuple[str, ...] = ()
    """The keys the state vector was concatenated from, in order (what a robot must send)."""

    def __len__(self) -> int:
        return len(self.fail)

    @property
    def episode_start(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.episode_frames)[:-1]]).astype(np.int64)

    @property
    def first(self) -> np.ndarray:
        first = np.zeros(len(self), dtype=bool)
        first[self.episode_start] = True
        return first

    def slices(self) -> list[slice]:
        return [slice(int(s), int(s) + int(n))
                for s, n in zip(self.episode_start, self.episode_frames, strict=True)]

    def select(self, episodes: Sequence[int]) -> Recording:
        """The recording of a subset of its episodes (in the order given)."""
        sl = self.slices()
        idx = np.concatenate([np.arange(sl[i].start, sl[i].stop) for i in episodes]
                             or [np.zeros(0, dtype=np.int64)])
        return Recording(
            cameras={k: v[idx] for k, v in self.cameras.items()}, state=self.state[idx],
            action=self.action[idx], fail=self.fail[idx],
            episode_frames=self.episode_frames[list(episodes)],
            distance=None if self.distance is None else self.distance[idx],
            privileged=None if self.privileged is None else self.privileged[idx],
            source=self.source, episode_ids=[self.episode_ids[i] for i in episodes],
            state_keys=self.state_keys)

    def failed_episodes(self) -> int:
        return sum(bool(self.fail[s].any()) for s in self.slices())

    def summary(self) -> dict[str, Any]:
        return {"episodes": len(self.episode_frames), "frames": len(self),
                "failed_episodes": self.failed_episodes(), "failed_frames": int(self.fail.sum()),
                "cameras": {k: list(v.shape[1:]) for k, v in self.cameras.items()},
                "state": self.state.shape[1], "action": self.action.shape[1]}


def concat(parts: Sequence[Recording]) -> Recording:
    if not parts:
        raise RecordingError("no episodes")
    names = list(parts[0].cameras)
    for p in parts[1:]:
        if list(p.cameras) != names:
            raise RecordingError(f"cameras differ between files: {names} and {list(p.cameras)}")
        if p.state_keys != parts[0].state_keys:
            raise RecordingError(f"state keys differ between files: {list(parts[0].state_keys)} "
                                 f"and {list(p.state_keys)} (choose them with --state)")

    def cat_opt(key: str) -> np.ndarray | None:
        vals = [getattr(p, key) for p in parts]
        if any(v is None for v in vals):
            return None
        return np.concatenate(vals)

    return Recording(
        cameras={k: np.concatenate([p.cameras[k] for p in parts]) for k in names},
        state=np.concatenate([p.state for p in parts]),
        action=np.concatenate([p.action for p in parts]),
        fail=np.concatenate([p.fail for p in parts]),
        episode_frames=np.concatenate([p.episode_frames for p in parts]),
        distance=cat_opt("distance"), privileged=cat_opt("privileged"),
        source="; ".join(dict.fromkeys(p.source for p in parts)),
        episode_ids=[e for p in parts for e in p.episode_ids], state_keys=parts[0].state_keys)


@dataclass(frozen=True)
class ReadOptions:
    """Which keys hold what (None: the format's default)."""

    cameras: tuple[str, ...] | None = None
    """ManiSkill: camera names under obs/sensor_data; LeRobot: image or video feature names."""
    state: tuple[str, ...] | None = None
    """Keys concatenated into the state vector (ManiSkill: paths under the trajectory group,
    default obs/agent/qpos; LeRobot: features, default observation.state)."""
    action: str = ""
    """Default: ``actions`` (ManiSkill), ``action`` (LeRobot)."""
    failure: str = "fail"
    distance: str | None = None
    """A per-frame privileged signed distance to failure (negative on failed frames)."""
    privileged: tuple[str, ...] = ()
    """Per-frame privileged training targets (never exported)."""
    progress: bool = True


def read(path: Path, opts: ReadOptions) -> Recording:
    """A ManiSkill .h5 file (its .json beside it) or a LeRobot dataset folder."""
    path = Path(path)
    if path.is_dir():
        if (path / "meta" / "info.json").is_file():
            return read_lerobot(path, opts)
        raise RecordingError(f"{path} is a folder without meta/info.json: not a LeRobot dataset "
                             "(for ManiSkill data give the .h5 file)")
    if path.suffix in (".h5", ".hdf5"):
        return read_maniskill(path, opts)
    if not path.exists():
        raise RecordingError(f"{path} does not exist")
    raise RecordingError(f"{path}: expected a ManiSkill trajectory (.h5 with its .json) or a "
                         "LeRobot dataset folder")


# -- ManiSkill ---------------------------------------------------------------------------------


def _traj_index(name: str) -> int:
    digits = re.sub(r"\D", "", name)
    return int(digits) if digits else -1


def read_maniskill(path: Path, opts: ReadOptions) -> Recording:
    import h5py

    meta_path = path.with_suffix(".json")
    if not meta_path.is_file():
        raise RecordingError(f"{path}: its episode metadata {meta_path.name} is missing "
                             "(RecordEpisode writes the .h5 and the .json side by side)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        raise RecordingError(f"{meta_path}: not JSON ({e})") from None
    env_id = (meta.get("env_info") or {}).get("env_id", "unknown env")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise RecordingError(f"{path}: not a readable HDF5 file ({e})") from None
    parts: list[Recording] = []
    with f:
        trajs = sorted((k for k in f if k.startswith("traj_")), key=_traj_index)
        if not trajs:
            raise RecordingError(f"{path}: no traj_<i> groups (found {sorted(f)[:10]})")
        for name in tqdm(trajs, desc=f"read {path.name}", disable=not opts.progress):
            parts.append(_maniskill_episode(f[name], f"{path}:{name}", opts))
    rec = concat(parts)
    rec.source = f"ManiSkill trajectories of {env_id} ({path.name})"
    return rec


MANISKILL_STATE = ("obs/agent/qpos", "obs/agent/qvel")
"""The default state of a ManiSkill trajectory: joint positions, and velocities if recorded."""


def default_state_keys(g: Any) -> tuple[str, ...]:
    """MANISKILL_STATE's keys that this trajectory group has (joint positions at least)."""
    agent = g["obs"]["agent"] if "obs" in g and "agent" in g["obs"] else {}
    return ("obs/agent/qpos", *(k for k in MANISKILL_STATE[1:] if k.rsplit("/", 1)[1] in agent))


def _get(g: Any, key: str, where: str) -> np.ndarray:
    node = g
    for part in key.strip("/").split("/"):
        if not hasattr(node, "keys") or part not in node:
            have = sorted(node.keys()) if hasattr(node, "keys") else []
            raise RecordingError(f"{where}: no {key!r} (at {part!r}; there: {have})")
        node = node[part]
    if hasattr(node, "keys"):
        raise RecordingError(f"{where}: {key!r} is a group ({sorted(node.keys())}), not an array")
    return np.asarray(node[()])


def _frames(x: np.ndarray, T: int, key: str, where: str) -> np.ndarray:
    """A per-frame array [T + 1, ...] from a per-frame one or a per-step one [T, ...] (the label
    after step t belongs to frame t + 1; frame 0 gets step 0's)."""
    if len(x) == T + 1:
        return x
    if len(x) == T:
        return np.concatenate([x[:1], x]) if T else x
    raise RecordingError(f"{where}: {key!r} has {len(x)} rows for {T} steps "
                         f"({T + 1} frames)")


def _maniskill_episode(g: Any, where: str, opts: ReadOptions) -> Recording:
    action = _get(g, opts.action or "actions", where).astype(np.float32)
    if action.ndim != 2:
        raise RecordingError(f"{where}: actions have shape {action.shape}, expected [T, A]")
    T = len(action)
    sensors = g["obs"]["sensor_data"] if "obs" in g and "sensor_data" in g["obs"] else None
    names = list(opts.cameras) if opts.cameras else (
        sorted(k for k in sensors if "rgb" in sensors[k]) if sensors is not None else [])
    if not names:
        raise RecordingError(f"{where}: no cameras (obs/sensor_data/*/rgb); record with an "
                             "rgb obs_mode, or give --cameras")
    cams = {}
    for c in names:
        img = _get(g, f"obs/sensor_data/{c}/rgb", where)
        if img.ndim != 4 or img.shape[-1] != 3 or img.dtype != np.uint8:
            raise RecordingError(f"{where}: camera {c!r} is {img.dtype} {list(img.shape)}, "
                                 "expected uint8 [T + 1, H, W, 3]")
        if len(img) != T + 1:
            raise RecordingError(f"{where}: camera {c!r} has {len(img)} frames for {T} actions")
        cams[c] = img
    keys = opts.state or default_state_keys(g)
    state = _state([_get(g, k, where) for k in keys], T + 1, where)
    fail = _frames(_get(g, opts.failure, where).astype(bool).reshape(T, -1).any(-1), T,
                   opts.failure, where)
    if T:
        fail = fail.copy()
        fail[0] = False  # the reset frame has no label of its own
    act = np.zeros((T + 1, action.shape[1]), dtype=np.float32)
    act[:T] = action
    dist = None
    if opts.distance:
        dist = _frames(_get(g, opts.distance, where).astype(np.float32).reshape(-1), T,
                       opts.distance, where)
    priv = None
    if opts.privileged:
        priv = _state([_get(g, k, where) for k in opts.privileged], T + 1, where)
    return Recording(cameras=cams, state=state, action=act, fail=fail,
                     episode_frames=np.array([T + 1]), distance=dist, privileged=priv,
                     episode_ids=[where], state_keys=tuple(keys))


def _state(arrays: list[np.ndarray], frames: int, where: str) -> np.ndarray:
    cols = []
    for x in arrays:
        x = np.asarray(x, dtype=np.float32)
        x = x.reshape(len(x), -1) if x.ndim != 1 else x[:, None]
        if len(x) != frames:
            raise RecordingError(f"{where}: a state key has {len(x)} rows for {frames} frames")
        cols.append(x)
    out = np.concatenate(cols, axis=1)
    if not np.isfinite(out).all():
        raise RecordingError(f"{where}: the state holds NaN or inf")
    return out


# -- LeRobot -----------------------------------------------------------------------------------


def read_lerobot(root: Path, opts: ReadOptions) -> Recording:
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise RecordingError("reading LeRobot datasets needs pyarrow (pip install "
                             "'skeptic[fit]')") from None
    info = json.loads((root / "meta" / "info.json").read_text())
    features: dict[str, Any] = info.get("features", {})
    files = sorted((root / "data").glob("**/*.parquet"))
    if not files:
        raise RecordingError(f"{root}: no parquet files under data/")
    tables = [pq.read_table(f) for f in tqdm(files, desc=f"read {root.name}",
                                               disable=not opts.progress)]
    columns = tables[0].column_names
    for k in ("episode_index", "frame_index"):
        if k not in columns:
            raise RecordingError(f"{root}: the data have no {k!r} column (have {columns})")
    visual = [k for k, v in features.items() if v.get("dtype") in ("image", "video")]
    cams = list(opts.cameras) if opts.cameras else visual
    if not cams:
        raise RecordingError(f"{root}: no image or video features in meta/info.json "
                             f"(features: {sorted(features)})")
    state_keys = list(opts.state or ("observation.state",))
    action_key = opts.action or "action"
    wanted = [*state_keys, action_key, opts.failure, *opts.privileged,
              *([opts.distance] if opts.distance else [])]
    for k in wanted:
        if k not in columns:
            raise RecordingError(f"{root}: no feature {k!r} in the data (have {columns}); "
                                 "choose with --state / --action / --failure")
    rows: dict[str, list[Any]] = {k: [] for k in ["episode_index", "frame_index", *wanted]}
    for t in tables:
        for k in rows:
            rows[k] += t.column(k).to_pylist()
    ep = np.asarray(rows["episode_index"], dtype=np.int64)
    fr = np.asarray(rows["frame_index"], dtype=np.int64)
    order = np.lexsort((fr, ep))
    ep, fr = ep[order], fr[order]

    def col(k: str) -> np.ndarray:
        vals = [rows[k][i] for i in order]
        try:
            return np.asarray(vals, dtype=np.float32).reshape(len(vals), -1)
        except (TypeError, ValueError):
            raise RecordingError(f"{root}: feature {k!r} is not numeric") from None

    images: dict[str, np.ndarray] = {}
    for c in cams:
        if c not in features:
            raise RecordingError(f"{root}: no camera feature {c!r} (have {visual})")
        if features[c].get("dtype") == "video":
            images[c] = _lerobot_video(root, info, c, ep, fr)
        elif c in columns:
            cells: list[Any] = []
            for t in tables:
                cells += t.column(c).to_pylist()
            images[c] = np.stack([_decode_image(cells[i], root, c) for i in order])
        else:
            raise RecordingError(f"{root}: camera {c!r} is neither in the parquet files nor a "
                                 "video feature")
    fail = col(opts.failure).reshape(-1) > 0.5
    state = np.concatenate([col(k) for k in state_keys], axis=1)
    action = col(action_key)
    episodes, counts = np.unique(ep, return_counts=True)
    for e, n in zip(episodes, counts, strict=True):
        got = fr[ep == e]
        if not np.array_equal(got, np.arange(n)):
            raise RecordingError(f"{root}: episode {e} has frames {got[:5].tolist()}..., not "
                                 f"0..{n - 1} in order")
    return Recording(
        cameras={_input_name(c): v for c, v in images.items()}, state=state, action=action,
        fail=fail, episode_frames=counts.astype(np.int64),
        distance=col(opts.distance).reshape(-1) if opts.distance else None,
        privileged=np.concatenate([col(k) for k in opts.privileged], axis=1)
        if opts.privileged else None,
        source=f"LeRobot dataset {root.name} ({info.get('robot_type') or 'robot'}, "
               f"{info.get('fps', '?')} fps)",
        episode_ids=[f"{root.name}:episode_{int(e)}" for e in episodes],
        state_keys=tuple(state_keys))


def _decode_image(cell: Any, root: Path, name: str) -> np.ndarray:
    from PIL import Image

    if isinstance(cell, dict):
        data = cell.get("bytes")
        if data is None and cell.get("path"):
            data = (root / cell["path"]).read_bytes()
    else:
        data = cell
    if not isinstance(data, bytes | bytearray):
        raise RecordingError(f"{root}: camera {name!r} cells are {type(cell).__name__}, "
                             "expected encoded image bytes")
    img = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    return img.astype(np.uint8)


def _lerobot_video(root: Path, info: dict, name: str, ep: np.ndarray,
                   fr: np.ndarray) -> np.ndarray:
    try:
        import av
    except ImportError:
        raise RecordingError(f"{root}: camera {name!r} is stored as video; decoding it needs "
                             "PyAV (pip install av)") from None
    template = info.get("video_path")
    if not template or "{episode_index" not in template:
        raise RecordingError(f"{root}: this video layout ({template!r}) is not supported; "
                             "LeRobot v2 layouts (one video per episode) are")
    out = []
    chunk = int(info.get("chunks_size", 1000))
    for e in np.unique(ep):
        path = root / template.format(episode_chunk=int(e) // chunk, video_key=name,
                                      episode_index=int(e))
        with av.open(str(path)) as v:
            frames = [f.to_ndarray(format="rgb24") for f in v.decode(video=0)]
        n = int((ep == e).sum())
        if len(frames) < n:
            raise RecordingError(f"{path}: {len(frames)} video frames for {n} data frames")
        out += frames[:n]
    return np.stack(out).astype(np.uint8)


def _input_name(feature: str) -> str:
    """A bundle input name from a feature name: observation.images.top -> images_top."""
    name = feature.removeprefix("observation.")
    name = re.sub(r"[^A-Za-z0-9_]", "_", name)
    return name if re.match(r"^[A-Za-z_]", name) else f"cam_{name}"
