"""Dataset registry and ``fetch``: where each recorded dataset comes from, and getting it safely.

:data:`REGISTRY` holds, for every dataset roboloc loads (:data:`roboloc.io.datasets.DATASETS`),
the original source (repository and commit), the licence and, for **every file**, its size and
SHA-256 (computed from the staged copies) and, where the file is a byte copy of an upstream file,
its URL at that commit. Files that were derived (decoded, subset, converted) or written for the
collection (its READMEs) have no upstream URL; they come from a mirror: any HTTP(S) or
``file://`` URL that serves a copy of the collection as ``MIRROR/FOLDER/PATH``.

:func:`fetch_dataset` downloads a dataset into ``TO/FOLDER``:

* every file is checked against its size and SHA-256 before it is kept; a mismatch is an error
  naming the file and both digests;
* a download that breaks off leaves ``TO/.FOLDER.part/PATH.part``; running the same fetch again
  resumes it with an HTTP ``Range`` request (a server that ignores ``Range`` makes it start over);
* the folder appears at ``TO/FOLDER`` only when complete and verified (one rename); an existing
  folder that verifies is left alone, one that does not is replaced only with ``overwrite``;
* an archive (zip / tar) is refused before anything is extracted if any member would land
  outside the folder: an absolute path, a ``..`` component, a symbolic or hard link, a device;
  its members are then checked against their own SHA-256;
* files are written with mode 0644, folders 0755.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import stat
import tarfile
import urllib.error
import urllib.parse
import urllib.request
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from roboloc.errors import ConfigError, DataError

__all__ = [
    "DOC_FILES",
    "REGISTRY",
    "FetchResult",
    "RegistryEntry",
    "RegistryFile",
    "describe",
    "fetch_dataset",
    "registry_entry",
    "safe_extract",
    "sha256_file",
    "verify_folder",
]

logger = logging.getLogger(__name__)

ProgressFn = Callable[[int, int], None]

_CHUNK = 1 << 16

DOC_FILES = frozenset({"README.md", "readme_upstream.txt", "LICENSE_CC-BY-SA-4.0.txt"})
"""File names that document a dataset (not read by a loader): without a mirror they are skipped
when they have no upstream URL, instead of failing the fetch."""


@dataclass(frozen=True)
class RegistryFile:
    """One file of a dataset.

    Attributes
    ----------
    path : str
        Path inside the dataset folder (POSIX separators).
    size : int
        Size in bytes.
    sha256 : str
        SHA-256 of the content (64 hex digits).
    url : str or None
        Original source URL of this exact file; None when it is derived or written for the
        collection (then only a mirror has it).
    extract : bool
        The file is an archive (zip or tar, optionally compressed) to unpack into the dataset
        folder; it is not kept. Its ``members`` are then the files it must yield.
    members : tuple of RegistryFile
        For an archive: the files it yields, verified after unpacking.
    """

    path: str
    size: int
    sha256: str
    url: str | None = None
    extract: bool = False
    members: tuple[RegistryFile, ...] = ()


@dataclass(frozen=True)
class RegistryEntry:
    """A dataset's source, licence and files.

    Attributes
    ----------
    name, folder, title : str
        Registry name, folder name under a datasets root, one-line description.
    licence : str
        As stated upstream.
    source : str
        Upstream repository URL.
    commit : str
        Commit the files were taken from.
    derived : str
        What is not a byte copy of the upstream files, and how it was made.
    files : tuple of RegistryFile
        Every file of the folder.
    """

    name: str
    folder: str
    title: str
    licence: str
    source: str
    commit: str
    derived: str
    files: tuple[RegistryFile, ...] = field(default_factory=tuple)

    @property
    def size(self) -> int:
        """Total bytes of the dataset's files."""
        return sum(sum(m.size for m in f.members) if f.extract else f.size for f in self.files)


_DERIVED = {
    "tuc_labyrinth": "README.md written for the collection; readme_upstream.txt and the licence "
    "are the upstream files beside the data (renamed)",
    "util_flight_const3": "every CSV decoded from the binary uSD log "
    "dataset/flight-dataset/binary-data/const3/const3-tdoa2-obs-log1 with upstream's cfusdlog; "
    "pose_vicon.csv adds the antenna position; anchors.csv from the survey file",
    "util_static_tdoa": "summary_all_98_tests.csv (error statistics of all 98 tests) and README.md",
    "lias_planar": "calibration_authors_tag_anchor.csv converted from the authors' "
    "{bias,slope,sigma}.xlsx; README.md",
    "ujiindoorloc_b0f1": "rows BUILDINGID 0 / FLOOR 1 and the 167 detected WAP columns of "
    "trainingData.csv / validationData.csv from UJIndoorLoc.zip; README.md",
    "uci_ble": "README.md",
}


def _build_registry() -> dict[str, RegistryEntry]:
    from roboloc.io._registry_data import FILES
    from roboloc.io.datasets import DATASETS

    out: dict[str, RegistryEntry] = {}
    for name, info in DATASETS.items():
        repo = info.source_repository.removeprefix("github.com/")
        raw = f"https://raw.githubusercontent.com/{repo}/{info.source_commit}/"
        files = tuple(
            RegistryFile(
                path,
                size,
                digest,
                raw + urllib.parse.quote(upstream) if upstream is not None else None,
            )
            for path, size, digest, upstream in FILES[info.folder]
        )
        out[name] = RegistryEntry(
            name=name,
            folder=info.folder,
            title=info.title,
            licence=info.licence,
            source=f"https://{info.source_repository}",
            commit=info.source_commit,
            derived=_DERIVED.get(name, ""),
            files=files,
        )
    return out


REGISTRY: dict[str, RegistryEntry] = _build_registry()
"""Every recorded dataset by registry name."""


def registry_entry(name: str) -> RegistryEntry:
    """The entry of ``name`` (registry name or folder name)."""
    if name in REGISTRY:
        return REGISTRY[name]
    for entry in REGISTRY.values():
        if entry.folder == name:
            return entry
    raise DataError(f"dataset {name!r}: unknown; known names {sorted(REGISTRY)}")


def sha256_file(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _expected_files(entry: RegistryEntry) -> list[RegistryFile]:
    out: list[RegistryFile] = []
    for f in entry.files:
        out.extend(f.members if f.extract else (f,))
    return out


def verify_folder(
    entry: RegistryEntry, folder: str | os.PathLike[str], *, skip: Iterable[str] = ()
) -> list[str]:
    """Problems of a dataset folder against the registry (empty: every file verifies).

    ``skip`` names files not expected (documentation fetched without a mirror).
    """
    base = Path(folder)
    skipped = set(skip)
    problems = []
    for f in _expected_files(entry):
        if f.path in skipped:
            continue
        p = base / f.path
        if not p.is_file():
            problems.append(f"{f.path}: missing")
        elif p.stat().st_size != f.size:
            problems.append(f"{f.path}: {p.stat().st_size} bytes, expected {f.size}")
        elif sha256_file(p) != f.sha256:
            problems.append(f"{f.path}: sha256 differs from the registry's {f.sha256[:12]}...")
    return problems


@dataclass(frozen=True)
class FetchResult:
    """What :func:`fetch_dataset` did.

    Attributes
    ----------
    path : Path
        The dataset folder.
    downloaded_bytes : int
        Bytes received in this call.
    resumed : tuple of str
        Files whose download was resumed from an earlier partial one.
    skipped : tuple of str
        Documentation files left out (no upstream URL, no mirror).
    already_present : bool
        The folder existed and verified; nothing was downloaded.
    """

    path: Path
    downloaded_bytes: int = 0
    resumed: tuple[str, ...] = ()
    skipped: tuple[str, ...] = ()
    already_present: bool = False


def _source_url(entry: RegistryEntry, f: RegistryFile, mirror: str | None) -> str | None:
    if mirror:
        base = mirror.rstrip("/")
        return f"{base}/{urllib.parse.quote(entry.folder)}/{urllib.parse.quote(f.path)}"
    return f.url


def _check_url(url: str) -> None:
    scheme = urllib.parse.urlsplit(url).scheme
    if scheme not in ("http", "https", "file"):
        raise ConfigError(f"--mirror {url}: expected an http://, https:// or file:// URL")


class _Progress:
    def __init__(self, total: int, on_progress: ProgressFn | None) -> None:
        self.done, self.total, self.cb = 0, total, on_progress

    def add(self, n: int) -> None:
        self.done += n
        if self.cb is not None:
            self.cb(self.done, max(self.total, self.done))


def _download(
    url: str, part: Path, f: RegistryFile, timeout: float, prog: _Progress
) -> tuple[int, bool]:
    """Download ``url`` into ``part`` (resuming it); returns (bytes received, resumed)."""
    have = part.stat().st_size if part.is_file() else 0
    if have > f.size:
        part.unlink()
        have = 0
    headers = {"User-Agent": "roboloc-fetch"}
    if have > 0:
        headers["Range"] = f"bytes={have}-"
    req = urllib.request.Request(url, headers=headers)
    received = 0
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            status = getattr(resp, "status", 200) or 200
            resumed = have > 0 and status == 206
            if resumed:
                crange = resp.headers.get("Content-Range", "")
                if not crange.startswith(f"bytes {have}-"):
                    raise DataError(
                        f"{url}: the server answered Range bytes={have}- with Content-Range "
                        f"{crange!r}; delete {part} and fetch again"
                    )
                prog.add(have)
            else:  # 200: the whole file (a server without Range support restarts it)
                have = 0
            with open(part, "ab" if resumed else "wb") as out:
                while True:
                    block = resp.read(_CHUNK)
                    if not block:
                        break
                    if have + received + len(block) > f.size:
                        raise DataError(
                            f"{url}: more than the registry's {f.size} bytes for {f.path}; "
                            "not the registered file"
                        )
                    out.write(block)
                    received += len(block)
                    prog.add(len(block))
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and have == f.size:  # nothing left to fetch
            prog.add(have)
            return 0, True
        raise DataError(f"{url}: HTTP {exc.code} {exc.reason} (file {f.path})") from exc
    except (urllib.error.URLError, OSError, TimeoutError) as exc:
        reason = getattr(exc, "reason", exc)
        raise DataError(
            f"{url}: download of {f.path} interrupted after {have + received} of {f.size} "
            f"bytes ({reason}); run the same fetch again to resume"
        ) from exc
    if have + received < f.size:
        raise DataError(
            f"{url}: download of {f.path} ended after {have + received} of {f.size} bytes; "
            "run the same fetch again to resume"
        )
    return received, resumed


def _verify_file(path: Path, f: RegistryFile, what: str) -> None:
    size = path.stat().st_size
    if size != f.size:
        path.unlink()
        raise DataError(f"{what}: {size} bytes, the registry expects {f.size}; file removed")
    got = sha256_file(path)
    if got != f.sha256:
        path.unlink()
        raise DataError(
            f"{what}: sha256 {got} differs from the registry's {f.sha256}; file removed "
            "(corrupt download or a different version of the file)"
        )


def _member_problem(name: str, kind: str) -> str | None:
    if kind != "file" and kind != "dir":
        return f"is a {kind}"
    if name.startswith(("/", "\\")) or (len(name) > 1 and name[1] == ":"):
        return "has an absolute path"
    parts = PurePosixPath(name.replace("\\", "/")).parts
    if ".." in parts:
        return "has a '..' component (path traversal)"
    return None


def safe_extract(archive: str | os.PathLike[str], dest: str | os.PathLike[str]) -> list[str]:
    """Unpack a zip or tar archive into ``dest``, refusing it whole if any member is unsafe.

    Every member is checked **before** anything is written: an absolute path, a ``..``
    component, a symbolic or hard link, a device or FIFO refuse the archive. Files are written
    with mode 0644 and folders 0755 (the archive's modes and owners are not used).

    Returns
    -------
    list of str
        The member files written (POSIX paths relative to ``dest``).

    Raises
    ------
    DataError
        Not a zip or tar archive, or an unsafe member (named).
    """
    src, base = Path(archive), Path(dest)
    base.mkdir(parents=True, exist_ok=True)
    root = base.resolve()
    written: list[str] = []

    def target_of(name: str) -> Path:
        p = (base / name).resolve()
        if p != root and root not in p.parents:
            raise DataError(f"{src.name}: member {name!r} would be written outside {base}")
        return p

    if zipfile.is_zipfile(src):
        with zipfile.ZipFile(src) as zf:
            infos = zf.infolist()
            for info in infos:
                mode = info.external_attr >> 16
                kind = "dir" if info.is_dir() else "file"
                if stat.S_ISLNK(mode):
                    kind = "symbolic link"
                problem = _member_problem(info.filename, kind)
                if problem:
                    raise DataError(
                        f"{src.name}: member {info.filename!r} {problem}; archive refused"
                    )
                target_of(info.filename)
            for info in infos:
                p = target_of(info.filename)
                if info.is_dir():
                    p.mkdir(parents=True, exist_ok=True)
                    continue
                p.parent.mkdir(parents=True, exist_ok=True)
                with zf.open(info) as fin, open(p, "wb") as fout:
                    shutil.copyfileobj(fin, fout, _CHUNK)
                written.append(PurePosixPath(info.filename).as_posix())
    elif tarfile.is_tarfile(src):
        with tarfile.open(src) as tf:
            members = tf.getmembers()
            for m in members:
                kind = (
                    "file"
                    if m.isfile()
                    else "dir"
                    if m.isdir()
                    else "symbolic link"
                    if m.issym()
                    else "hard link"
                    if m.islnk()
                    else "device or FIFO"
                )
                problem = _member_problem(m.name, kind)
                if problem:
                    raise DataError(f"{src.name}: member {m.name!r} {problem}; archive refused")
                target_of(m.name)
            for m in members:
                p = target_of(m.name)
                if m.isdir():
                    p.mkdir(parents=True, exist_ok=True)
                    continue
                p.parent.mkdir(parents=True, exist_ok=True)
                member = tf.extractfile(m)
                if member is None:  # pragma: no cover - isfile() members always have data
                    raise DataError(f"{src.name}: member {m.name!r} has no data")
                with member, open(p, "wb") as fout:
                    shutil.copyfileobj(member, fout, _CHUNK)
                written.append(PurePosixPath(m.name).as_posix())
    else:
        raise DataError(f"{src.name}: not a zip or tar archive")
    _fix_modes(base)
    return written


def _fix_modes(folder: Path) -> None:
    os.chmod(folder, 0o755)
    for dirpath, dirnames, filenames in os.walk(folder):
        for d in dirnames:
            os.chmod(os.path.join(dirpath, d), 0o755)
        for name in filenames:
            os.chmod(os.path.join(dirpath, name), 0o644)


def fetch_dataset(
    dataset: str | RegistryEntry,
    to: str | os.PathLike[str],
    *,
    mirror: str | None = None,
    overwrite: bool = False,
    timeout: float = 30.0,
    on_progress: ProgressFn | None = None,
) -> FetchResult:
    """Download a dataset into ``to/FOLDER``, verified, atomically, resuming a partial run.

    Parameters
    ----------
    dataset : str or RegistryEntry
        Registry name (or folder name), or an entry (tests, private registries).
    to : path
        Folder that holds the dataset folders (created if needed); the dataset lands in
        ``to / entry.folder``, which ``roboloc.io.datasets`` finds with ``root=to``.
    mirror : str, optional
        Base URL of a copy of the collection (``MIRROR/FOLDER/PATH``); needed for derived
        files, used for every file when given.
    overwrite : bool
        Replace an existing folder that does not verify.
    timeout : float
        Socket timeout (s) of each request.
    on_progress : callable, optional
        ``on_progress(bytes_done, bytes_total)``.

    Returns
    -------
    FetchResult

    Raises
    ------
    DataError
        A derived file and no mirror, an HTTP or network error, a short or oversized download,
        a checksum mismatch, an unsafe archive (each named).
    ConfigError
        The folder exists and does not verify, without ``overwrite``; a bad mirror URL.
    """
    entry = dataset if isinstance(dataset, RegistryEntry) else registry_entry(dataset)
    base = Path(to)
    target = base / entry.folder
    if mirror:
        _check_url(mirror)
    skipped = tuple(
        f.path for f in entry.files if not mirror and f.url is None and f.path in DOC_FILES
    )
    if target.exists():
        problems = (
            verify_folder(entry, target, skip=skipped) if target.is_dir() else ["not a folder"]
        )
        if not problems:
            return FetchResult(target, skipped=skipped, already_present=True)
        if not overwrite:
            raise ConfigError(
                f"{target}: already exists and does not verify ({problems[0]}"
                f"{f'; {len(problems) - 1} more' if len(problems) > 1 else ''}); pass "
                "--overwrite to fetch it again"
            )
    missing = [
        f.path
        for f in entry.files
        if f.path not in skipped and _source_url(entry, f, mirror) is None
    ]
    if missing:
        raise DataError(
            f"dataset {entry.name!r}: {len(missing)} file(s) are not on the original source "
            f"({missing[0]}{', ...' if len(missing) > 1 else ''}: {entry.derived or 'derived'}); "
            "fetch from a copy of the collection with --mirror URL"
        )
    for f in [*entry.files, *(m for g in entry.files for m in g.members)]:
        problem = _member_problem(f.path, "file")
        if problem or not f.path or _member_problem(entry.folder, "file") or "/" in entry.folder:
            raise DataError(
                f"registry entry {entry.name!r}: file {f.path!r} in folder {entry.folder!r}: "
                f"{problem or 'not a plain relative path'}"
            )
    base.mkdir(parents=True, exist_ok=True)
    staging = base / f".{entry.folder}.part"
    staging.mkdir(exist_ok=True)
    todo = [f for f in entry.files if f.path not in skipped]
    prog = _Progress(sum(f.size for f in todo), on_progress)
    received, resumed = 0, []
    for f in todo:
        url = _source_url(entry, f, mirror)
        assert url is not None
        final = staging / (f".archive-{Path(f.path).name}" if f.extract else f.path)
        if f.extract and all((staging / m.path).is_file() for m in f.members):
            prog.add(f.size)  # unpacked by an earlier, interrupted run; verified below
            continue
        if final.is_file() and final.stat().st_size == f.size and sha256_file(final) == f.sha256:
            prog.add(f.size)  # completed by an earlier, interrupted run
        else:
            final.parent.mkdir(parents=True, exist_ok=True)
            part = final.with_name(final.name + ".part")
            n, was_resumed = _download(url, part, f, timeout, prog)
            received += n
            if was_resumed:
                resumed.append(f.path)
            _verify_file(part, f, f"{url} ({f.path})")
            os.replace(part, final)
        if f.extract:
            safe_extract(final, staging)
            final.unlink()
            for m in f.members:
                p = staging / m.path
                if not p.is_file():
                    raise DataError(f"{f.path}: archive lacks member {m.path!r}")
                _verify_file(p, m, f"{f.path} member {m.path}")
    problems = verify_folder(entry, staging, skip=skipped)
    if problems:
        raise DataError(f"{entry.name}: fetched folder does not verify: {problems[0]}")
    _fix_modes(staging)
    from roboloc.io.atomic import replace_directory

    replace_directory(staging, target, overwrite=True)
    logger.info("fetched %s into %s (%d bytes)", entry.name, target, received)
    return FetchResult(target, received, tuple(resumed), skipped)


def describe(entry: RegistryEntry) -> dict[str, Any]:
    """A JSON-able description of an entry (``roboloc datasets info``)."""
    return {
        "name": entry.name,
        "folder": entry.folder,
        "title": entry.title,
        "licence": entry.licence,
        "source": entry.source,
        "commit": entry.commit,
        "derived": entry.derived,
        "size_bytes": entry.size,
        "files": [
            {"path": f.path, "size": f.size, "sha256": f.sha256, "url": f.url} for f in entry.files
        ],
    }
