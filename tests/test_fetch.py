"""``roboloc datasets fetch``: checksums, resume, atomic output, unsafe archives.

A local HTTP server on 127.0.0.1 (``http.server`` in a thread, with ``Range`` support written
here) serves fixture files generated in the test; the registry entries are built here with the
fixtures' sha256 (hashlib), so every check has an independent answer. One test serves a real
dataset folder from ../shared/datasets as a mirror and checks it against the shipped registry.
"""

from __future__ import annotations

import hashlib
import io
import re
import tarfile
import threading
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from roboloc.cli.main import main
from roboloc.errors import ConfigError, DataError
from roboloc.io.registry import (
    REGISTRY,
    RegistryEntry,
    RegistryFile,
    fetch_dataset,
    safe_extract,
    sha256_file,
    verify_folder,
)


@dataclass
class ServerState:
    root: Path
    range_support: bool = True
    cut_after: dict[str, int] = field(default_factory=dict)  # path -> bytes, once
    requests: list[tuple[str, str | None, int]] = field(default_factory=list)  # path, Range, sent


def _handler(state: ServerState) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:  # quiet
            pass

        def do_GET(self) -> None:
            from urllib.parse import unquote

            rel = unquote(self.path.lstrip("/"))
            p = state.root / rel
            if not p.is_file():
                state.requests.append((rel, None, 0))
                self.send_error(404)
                return
            data = p.read_bytes()
            rng = self.headers.get("Range")
            start = 0
            m = re.fullmatch(r"bytes=(\d+)-", rng or "")
            if m and state.range_support:
                start = int(m.group(1))
                if start >= len(data):
                    state.requests.append((rel, rng, 0))
                    self.send_response(416)
                    self.send_header("Content-Range", f"bytes */{len(data)}")
                    self.end_headers()
                    return
                self.send_response(206)
                self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
            else:
                self.send_response(200)
            body = data[start:]
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            cut = state.cut_after.pop(rel, None)
            sent = body if cut is None else body[:cut]
            # Record before writing: the client may finish (and the test read the list)
            # before this thread runs again once the last byte is out.
            state.requests.append((rel, rng, len(sent)))
            self.wfile.write(sent)
            self.wfile.flush()
            if cut is not None:
                self.close_connection = True

    return Handler


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[str, ServerState]]:
    state = ServerState(root=tmp_path / "served")
    state.root.mkdir()
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _handler(state))
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}", state
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=5)


def _fixture_files(root: Path, seed: int = 0) -> dict[str, bytes]:
    rng = np.random.default_rng(seed)
    files = {
        "data.bin": rng.integers(0, 256, 300_000, dtype=np.uint8).tobytes(),
        "sub dir/table.csv": ("t,x\n" + "".join(f"{i},{i * 0.5}\n" for i in range(2000))).encode(),
    }
    for rel, data in files.items():
        (root / "ds" / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / "ds" / rel).write_bytes(data)
    return files


def _entry(
    base_url: str, files: dict[str, bytes], reg: tuple[RegistryFile, ...] | None = None
) -> RegistryEntry:
    from urllib.parse import quote

    if reg is None:
        reg = tuple(
            RegistryFile(rel, len(d), hashlib.sha256(d).hexdigest(), f"{base_url}/ds/{quote(rel)}")
            for rel, d in files.items()
        )
    return RegistryEntry(
        name="fixture",
        folder="fixture_ds",
        title="fixture",
        licence="CC0",
        source=base_url,
        commit="0" * 40,
        derived="",
        files=reg,
    )


def test_fetch_verifies_and_writes_atomically(server, tmp_path: Path) -> None:
    url, state = server
    files = _fixture_files(state.root)
    entry = _entry(url, files)
    seen: list[tuple[int, int]] = []
    res = fetch_dataset(entry, tmp_path / "to", on_progress=lambda a, b: seen.append((a, b)))
    assert res.path == tmp_path / "to" / "fixture_ds" and not res.already_present
    for rel, data in files.items():
        p = res.path / rel
        assert p.read_bytes() == data
        assert p.stat().st_mode & 0o777 == 0o644
    assert (res.path / "sub dir").stat().st_mode & 0o777 == 0o755
    assert sorted(p.name for p in (tmp_path / "to").iterdir()) == ["fixture_ds"]  # no staging
    total = sum(len(d) for d in files.values())
    assert seen[-1] == (total, total) and res.downloaded_bytes == total
    n = len(state.requests)
    again = fetch_dataset(entry, tmp_path / "to")
    assert again.already_present and len(state.requests) == n  # verified, nothing downloaded


def test_interrupted_download_resumes_with_range(server, tmp_path: Path) -> None:
    url, state = server
    files = _fixture_files(state.root)
    entry = _entry(url, files)
    state.cut_after["ds/data.bin"] = 120_000
    with pytest.raises(
        DataError, match=r"data\.bin .*120000 of 300000 bytes.*run the same fetch again"
    ):
        fetch_dataset(entry, tmp_path / "to", timeout=5)
    assert not (tmp_path / "to" / "fixture_ds").exists()  # nothing partial at the target
    part = tmp_path / "to" / ".fixture_ds.part" / "data.bin.part"
    assert part.stat().st_size == 120_000
    res = fetch_dataset(entry, tmp_path / "to", timeout=5)
    assert res.resumed == ("data.bin",)
    last = [r for r in state.requests if r[0] == "ds/data.bin"][-1]
    assert last == ("ds/data.bin", "bytes=120000-", 180_000)
    assert (res.path / "data.bin").read_bytes() == files["data.bin"]


def test_server_without_range_support_restarts(server, tmp_path: Path) -> None:
    url, state = server
    files = _fixture_files(state.root)
    entry = _entry(url, files)
    state.range_support = False
    state.cut_after["ds/data.bin"] = 50_000
    with pytest.raises(DataError, match=r"interrupted|ended after"):
        fetch_dataset(entry, tmp_path / "to", timeout=5)
    res = fetch_dataset(entry, tmp_path / "to", timeout=5)
    assert res.resumed == ()
    assert (res.path / "data.bin").read_bytes() == files["data.bin"]


def test_checksum_mismatch_is_refused(server, tmp_path: Path) -> None:
    url, state = server
    files = _fixture_files(state.root)
    good = _entry(url, files)
    bad_file = RegistryFile(good.files[0].path, good.files[0].size, "ab" * 32, good.files[0].url)
    bad = _entry(url, files, (bad_file, good.files[1]))
    with pytest.raises(
        DataError, match=r"data\.bin\): sha256 [0-9a-f]{64} differs from the registry's abab"
    ):
        fetch_dataset(bad, tmp_path / "to")
    assert not (tmp_path / "to" / "fixture_ds").exists()
    assert not (tmp_path / "to" / ".fixture_ds.part" / "data.bin.part").exists()
    # a file that changed after the fetch: the folder no longer verifies -> --overwrite
    res = fetch_dataset(good, tmp_path / "to")
    (res.path / "data.bin").write_bytes(b"changed")
    assert verify_folder(good, res.path) == ["data.bin: 7 bytes, expected 300000"]
    with pytest.raises(ConfigError, match=r"does not verify \(data\.bin: 7 bytes.*--overwrite"):
        fetch_dataset(good, tmp_path / "to")
    fetch_dataset(good, tmp_path / "to", overwrite=True)
    assert sha256_file(res.path / "data.bin") == hashlib.sha256(files["data.bin"]).hexdigest()


def test_404_is_one_line(server, tmp_path: Path) -> None:
    url, state = server
    files = _fixture_files(state.root)
    (state.root / "ds" / "data.bin").unlink()
    with pytest.raises(DataError, match=r"HTTP 404") as info:
        fetch_dataset(_entry(url, files), tmp_path / "to")
    assert "\n" not in str(info.value)


# ------------------------------------------------------------------------------- archives
def _zip(path: Path, members: list[tuple[str, bytes, int | None]]) -> None:
    with zipfile.ZipFile(path, "w") as zf:
        for name, data, mode in members:
            info = zipfile.ZipInfo(name)
            if mode is not None:
                info.external_attr = mode << 16
            zf.writestr(info, data)


def _tar(path: Path, members: list[tarfile.TarInfo | tuple[str, bytes]]) -> None:
    with tarfile.open(path, "w:gz") as tf:
        for m in members:
            if isinstance(m, tarfile.TarInfo):
                tf.addfile(m)
            else:
                info = tarfile.TarInfo(m[0])
                info.size = len(m[1])
                tf.addfile(info, io.BytesIO(m[1]))


def _link(name: str, target: str, kind: bytes) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, target
    return info


@pytest.mark.parametrize(
    ("kind", "members", "pattern"),
    [
        (
            "zip",
            [("ok.txt", b"a", None), ("../evil.txt", b"x", None)],
            r"'\.\./evil\.txt' has a '\.\.'",
        ),
        ("zip", [("/tmp/evil.txt", b"x", None)], r"'/tmp/evil\.txt' has an absolute path"),
        ("zip", [("a/../../evil.txt", b"x", None)], r"has a '\.\.' component"),
        ("zip", [("link", b"/etc/passwd", 0o120777)], r"'link' is a symbolic link"),
        ("tar", [("ok.txt", b"a"), ("../evil.txt", b"x")], r"'\.\./evil\.txt' has a '\.\.'"),
        ("tar", [("/abs/evil.txt", b"x")], r"has an absolute path"),
        (
            "tar",
            [_link("link", "/etc", tarfile.SYMTYPE), ("link/evil.txt", b"x")],
            r"'link' is a symbolic link",
        ),
        ("tar", [_link("hard", "/etc/passwd", tarfile.LNKTYPE)], r"'hard' is a hard link"),
        ("tar", [_link("dev", "", tarfile.CHRTYPE)], r"'dev' is a device or FIFO"),
    ],
)
def test_unsafe_archives_are_refused_before_writing(
    kind: str, members: list, pattern: str, tmp_path: Path
) -> None:
    arc = tmp_path / f"a.{kind}"
    (_zip if kind == "zip" else _tar)(arc, members)
    dest = tmp_path / "deep" / "dest"
    with pytest.raises(DataError, match=pattern + ".*archive refused"):
        safe_extract(arc, dest)
    assert not (tmp_path / "deep" / "evil.txt").exists() and not (tmp_path / "evil.txt").exists()
    assert list(dest.iterdir()) == []  # refused whole: not even the safe member was written


def test_archive_in_registry_is_unpacked_and_members_verified(server, tmp_path: Path) -> None:
    url, state = server
    a, b = b"alpha\n" * 1000, b"beta\n" * 3000
    (state.root / "ds").mkdir()
    _tar(state.root / "ds" / "pack.tar.gz", [("x/a.txt", a), ("b.txt", b)])
    _zip(state.root / "ds" / "pack.zip", [("c.txt", a + b, None)])
    members = (
        RegistryFile("x/a.txt", len(a), hashlib.sha256(a).hexdigest()),
        RegistryFile("b.txt", len(b), hashlib.sha256(b).hexdigest()),
    )
    c = RegistryFile("c.txt", len(a + b), hashlib.sha256(a + b).hexdigest())

    def archive(name: str, mem: tuple[RegistryFile, ...]) -> RegistryFile:
        data = (state.root / "ds" / name).read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        return RegistryFile(name, len(data), digest, f"{url}/ds/{name}", True, mem)

    entry = _entry(url, {}, (archive("pack.tar.gz", members), archive("pack.zip", (c,))))
    res = fetch_dataset(entry, tmp_path / "to")
    got = sorted(p.relative_to(res.path).as_posix() for p in res.path.rglob("*") if p.is_file())
    assert got == ["b.txt", "c.txt", "x/a.txt"]
    assert (res.path / "x" / "a.txt").read_bytes() == a
    assert (res.path / "c.txt").stat().st_mode & 0o777 == 0o644
    bad = RegistryFile("b.txt", len(b), "0" * 64)
    broken = _entry(url, {}, (archive("pack.tar.gz", (members[0], bad)),))
    with pytest.raises(DataError, match=r"pack\.tar\.gz member b\.txt: sha256"):
        fetch_dataset(broken, tmp_path / "to2")


# ------------------------------------------------------------------ the shipped registry / CLI
def test_registry_lists_every_file_with_its_checksum(datasets_dir: Path) -> None:
    """The registry's sha256 of every staged file, recomputed here with hashlib."""
    for entry in REGISTRY.values():
        folder = datasets_dir / entry.folder
        if not folder.is_dir():
            continue
        on_disk = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
        assert sorted(f.path for f in entry.files) == on_disk, entry.name
        for f in entry.files:
            data = (folder / f.path).read_bytes()
            assert (len(data), hashlib.sha256(data).hexdigest()) == (f.size, f.sha256), f.path
        assert entry.licence and entry.source.startswith("https://github.com/")
        assert len(entry.commit) == 40


def test_cli_fetch_from_a_mirror_of_the_collection(
    datasets_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Serve the real uci_ble folder over HTTP as a mirror; fetch verifies the shipped sums."""
    if not (datasets_dir / "uci_ble_rssi_ibeacon").is_dir():
        pytest.skip("uci_ble_rssi_ibeacon not found in ../shared/datasets")
    state = ServerState(root=datasets_dir)
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _handler(state))
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        mirror = f"http://127.0.0.1:{httpd.server_address[1]}"
        argv = ["datasets", "fetch", "uci_ble", "--to", str(tmp_path / "d"), "--mirror", mirror]
        assert main(argv) == 0
        out = capsys.readouterr().out
        assert "fetched uci_ble into" in out and "verified" in out
        got = tmp_path / "d" / "uci_ble_rssi_ibeacon"
        for name in ("README.md", "iBeacon_RSSI_Labeled.csv"):
            assert (got / name).read_bytes() == (
                datasets_dir / "uci_ble_rssi_ibeacon" / name
            ).read_bytes()
        from roboloc.io.datasets import load_uci_ble

        assert len(load_uci_ble(root=tmp_path / "d")) == 1420
        assert main(argv) == 0
        assert "already present" in capsys.readouterr().out
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=5)


def test_cli_list_info_and_derived_files_need_a_mirror(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--json", "datasets", "list"]) == 0
    import json

    rows = json.loads(capsys.readouterr().out)["datasets"]
    assert [r["name"] for r in rows] == list(REGISTRY)
    assert main(["--json", "datasets", "info", "tuc_labyrinth"]) == 0
    info = json.loads(capsys.readouterr().out)
    data = next(f for f in info["files"] if f["path"] == "Data_Indoor_UWB.txt")
    assert data["url"].startswith("https://raw.githubusercontent.com/TUC-ProAut/libRSF/472342e")
    assert data["sha256"] == REGISTRY["tuc_labyrinth"].files[0].sha256
    assert main(["datasets", "fetch", "util_flight_const3", "--to", str(tmp_path / "d")]) == 1
    err = capsys.readouterr().err
    assert "not on the original source" in err and "--mirror" in err and err.count("\n") == 1
    assert not (tmp_path / "d").exists()
    assert main(["datasets", "info", "nope"]) == 1
    assert "unknown" in capsys.readouterr().err


def test_file_mirror(tmp_path: Path) -> None:
    """A mirror given as a file:// URL (a copy of the collection on a shared drive)."""
    root = tmp_path / "copy"
    files = _fixture_files(root)
    entry = _entry("unused", files)
    entry = RegistryEntry(**{**entry.__dict__, "folder": "ds"})
    res = fetch_dataset(entry, tmp_path / "to", mirror=root.as_uri())
    assert (res.path / "sub dir" / "table.csv").read_bytes() == files["sub dir/table.csv"]
    with pytest.raises(ConfigError, match="expected an http"):
        fetch_dataset(entry, tmp_path / "to2", mirror="ftp://x")


def test_registry_entry_paths_must_stay_inside(tmp_path: Path) -> None:
    bad = RegistryEntry(
        "x",
        "x_ds",
        "x",
        "CC0",
        "s",
        "0" * 40,
        "",
        (RegistryFile("../up", 1, "0" * 64, "http://127.0.0.1:9/a"),),
    )
    with pytest.raises(DataError, match=r"file '\.\./up'.*'\.\.' component"):
        fetch_dataset(bad, tmp_path / "to")
    assert not (tmp_path / "to").exists()


def test_cli_verify(datasets_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    if not (datasets_dir / "uci_ble_rssi_ibeacon").is_dir():
        pytest.skip("uci_ble_rssi_ibeacon not found in ../shared/datasets")
    assert main(["datasets", "verify", "uci_ble", "--path", str(datasets_dir)]) == 0
    assert "every size and sha256 as registered" in capsys.readouterr().out
    copy = tmp_path / "c" / "uci_ble_rssi_ibeacon"
    shutil.copytree(datasets_dir / "uci_ble_rssi_ibeacon", copy)
    copy.chmod(0o755)
    (copy / "README.md").chmod(0o644)
    with open(copy / "README.md", "a", encoding="utf-8") as fh:
        fh.write("edited\n")
    assert main(["datasets", "verify", "uci_ble", "--path", str(tmp_path / "c")]) == 1
    err = capsys.readouterr().err
    assert "README.md: 1625 bytes, expected 1618" in err and err.count("\n") == 1
