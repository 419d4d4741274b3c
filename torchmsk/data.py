"""Finding data files: one mechanism for the library, the CLI, the configs and the tests.

A data file is named either by a path on disk or by a *data key*: a path relative to a data root,
such as ``opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim`` or
``cmu-mocap/cmu_10_01_soccer_kick_poserskel.bvh``. :func:`resolve` looks, in this order:

1. **an explicit path** — the name itself, if it is an existing file (absolute, or relative to the
   current directory), or ``root / key`` when the caller passes ``root=``;
2. **the ``TORCHMSK_DATA`` environment variable** — a data root (CI and the tests set it to
   ``../shared/data``): ``$TORCHMSK_DATA / key``;
3. **the user cache, filled by download** — ``opensim-models/...`` keys are files of the public
   opensim-models repository at the pinned commit ``20a888b9``; with ``download=True`` (or
   ``TORCHMSK_DOWNLOAD=1``) a missing file is fetched from GitHub into ``$TORCHMSK_CACHE``
   (default ``~/.cache/torchmsk``), checked against the SHA-256 recorded in
   ``torchmsk/data_manifest.json`` and written atomically. A file already in the cache is
   re-checked against its checksum before use.

If none of them provides the file, :class:`~torchmsk.errors.DataNotFoundError` says which of the
three to provide. Nothing is ever fetched silently: downloads happen only when asked for.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import urllib.request
from pathlib import Path

from .atomic import atomic_path
from .errors import DataNotFoundError

ENV_DATA = "TORCHMSK_DATA"
ENV_CACHE = "TORCHMSK_CACHE"
ENV_DOWNLOAD = "TORCHMSK_DOWNLOAD"

__all__ = ["resolve", "data_root", "cache_root", "config_dir", "ENV_DATA"]

ENV_CONFIGS = "TORCHMSK_CONFIGS"


def config_dir() -> Path:
    """torchmsk's configs (Hydra experiment configs, BVH maps): ``$TORCHMSK_CONFIGS``, else the
    repository's ``configs/`` beside the package (source or editable install), else the copy
    installed as ``torchmsk/configs``."""
    value = os.environ.get(ENV_CONFIGS)
    if value:
        return Path(value).expanduser()
    here = Path(__file__).resolve().parent
    for candidate in (here.parent / "configs", here / "configs"):
        if (candidate / "convert.yaml").is_file():
            return candidate
    raise DataNotFoundError(f"torchmsk's configs (convert.yaml) are not beside {here}; reinstall "
                            f"torchmsk or set {ENV_CONFIGS} to its configs/ folder")


@functools.lru_cache(maxsize=1)
def _manifest() -> dict:
    with open(Path(__file__).with_name("data_manifest.json"), encoding="utf-8") as f:
        return json.load(f)


def data_root() -> Path | None:
    """The data root named by ``$TORCHMSK_DATA``, or None when it is unset."""
    value = os.environ.get(ENV_DATA)
    if not value:
        return None
    root = Path(value).expanduser()
    if not root.is_dir():
        raise DataNotFoundError(f"{ENV_DATA}={value!r} is not a directory")
    return root


def cache_root() -> Path:
    """Where downloaded data files live: ``$TORCHMSK_CACHE`` or ``~/.cache/torchmsk``."""
    return Path(os.environ.get(ENV_CACHE, "~/.cache/torchmsk")).expanduser()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _pinned(key: str) -> tuple[str, str] | None:
    """(url, sha256) of a data key that can be downloaded, else None."""
    collection, _, rel = key.partition("/")
    entry = _manifest().get(collection)
    if entry is None or rel not in entry["files"]:
        return None
    return entry["url"].format(path=rel), entry["files"][rel]


def _download(url: str, sha256: str, dest: Path) -> None:
    with atomic_path(dest) as tmp, open(tmp, "wb") as out:
        try:
            response = urllib.request.urlopen(url, timeout=60)
        except OSError as e:  # URLError, HTTPError, timeouts
            raise DataNotFoundError(
                f"could not download {url}: {e}. Without a network, set {ENV_DATA} to a data "
                f"root or pass an existing path") from e
        h = hashlib.sha256()
        with response:
            for block in iter(lambda: response.read(1 << 20), b""):
                h.update(block)
                out.write(block)
        if h.hexdigest() != sha256:
            raise DataNotFoundError(
                f"downloaded {url} but its SHA-256 is {h.hexdigest()}, expected {sha256}; "
                f"the file was not kept")


def resolve(name: str | os.PathLike, *, root: str | os.PathLike | None = None,
            download: bool | None = None) -> Path:
    """The path of a data file named by a path or a data key (see the module docstring).

    Args:
        name: an existing file path, or a data key relative to a data root.
        root: an explicit data root to look in first (beside the name as a path).
        download: fetch a pinned file into the user cache if it is nowhere else.
            None reads ``$TORCHMSK_DOWNLOAD`` (``1``/``true`` to allow).
    Returns:
        The file's path.
    Raises:
        DataNotFoundError: when no mechanism provides the file; the message says what to set.
    """
    path = Path(name).expanduser()
    if path.is_file():
        return path
    key = Path(name).as_posix().lstrip("/")
    looked: list[str] = [str(path)]
    if root is not None:
        candidate = Path(root).expanduser() / key
        if candidate.is_file():
            return candidate
        looked.append(str(candidate))
    env_root = data_root()
    if env_root is not None:
        candidate = env_root / key
        if candidate.is_file():
            return candidate
        looked.append(str(candidate))
    pinned = _pinned(key)
    if pinned is not None:
        url, sha = pinned
        cached = cache_root() / key
        if cached.is_file():
            if _sha256(cached) == sha:
                return cached
            raise DataNotFoundError(
                f"cached data file {cached} does not match its pinned SHA-256 {sha}; delete it "
                f"to download it again")
        if download is None:
            download = os.environ.get(ENV_DOWNLOAD, "").lower() in ("1", "true", "yes")
        if download:
            _download(url, sha, cached)
            return cached
        looked.append(str(cached))
    hint = (f"or allow a download of the pinned opensim-models file into {cache_root()} "
            f"(download=True or {ENV_DOWNLOAD}=1)" if pinned is not None else
            "(this file is not one of the pinned downloadable opensim-models files)")
    raise DataNotFoundError(
        f"data file {str(name)!r} not found (looked in: {', '.join(looked)}). Give an existing "
        f"path, or set {ENV_DATA} to a data root that holds {key!r} (e.g. "
        f"{ENV_DATA}=../shared/data), {hint}.")
