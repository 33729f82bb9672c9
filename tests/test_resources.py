"""The examples and docs ship with the package: a build carries exactly the repository's
files, an installed copy finds them, and `roboloc examples copy` gives files that run."""

from __future__ import annotations

import os
import subprocess
import sys

from conftest import REPO
from roboloc.cli.main import main
from roboloc.resources import doc_path, docs, example_path, examples


def test_build_bundles_every_example_and_doc_byte_for_byte(tmp_path):
    lib = tmp_path / "lib"
    subprocess.run(
        [sys.executable, "setup.py", "-q", "build_py", "--build-lib", str(lib)],
        cwd=REPO,
        check=True,
        capture_output=True,
    )
    for folder, pattern in (("examples", "*.toml"), ("docs", "*.md")):
        repo_files = sorted(p.name for p in (REPO / folder).glob(pattern))
        built = lib / "roboloc" / "_bundled" / folder
        assert sorted(p.name for p in built.iterdir()) == repo_files
        for name in repo_files:
            assert (built / name).read_bytes() == (REPO / folder / name).read_bytes()
    # the built package, imported from elsewhere, finds its bundled copy (not the checkout)
    env = {**os.environ, "PYTHONPATH": str(lib)}
    out = subprocess.run(
        [sys.executable, "-c", "import roboloc.resources as r; print(r.example_path('paper_lab'))"],
        cwd=tmp_path,
        env=env,
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    assert out == str(lib / "roboloc" / "_bundled" / "examples" / "paper_lab.toml")


def test_resources_list_the_repository_files():
    assert examples() == sorted(p.stem for p in (REPO / "examples").glob("*.toml"))
    assert docs() == sorted(p.stem for p in (REPO / "docs").glob("*.md"))
    assert (
        example_path("paper_lab.toml").read_bytes()
        == (REPO / "examples" / "paper_lab.toml").read_bytes()
    )
    assert doc_path("log_format") == (REPO / "docs" / "log_format.md").resolve()


def test_examples_copy_then_simulate_in_any_folder(tmp_path, capsys):
    dest = tmp_path / "ex"
    assert main(["examples", "copy", str(dest)]) == 0
    assert sorted(p.stem for p in dest.glob("*.toml")) == examples()
    assert oct((dest / "paper_lab.toml").stat().st_mode & 0o777) == "0o644"
    capsys.readouterr()
    assert main(["examples", "copy", str(dest)]) == 1  # refuses to overwrite
    assert "--overwrite" in capsys.readouterr().err
    assert (
        main(["--quiet", "simulate", str(dest / "corridor.toml"), "--out", str(tmp_path / "l")])
        == 0
    )
    assert (tmp_path / "l" / "meta.toml").is_file()


def test_docs_show_prints_the_document(capsys):
    assert main(["docs", "show", "log_format"]) == 0
    assert capsys.readouterr().out.rstrip("\n") == (
        REPO / "docs" / "log_format.md"
    ).read_text().rstrip("\n")
    assert main(["docs", "show", "nope"]) == 1
    assert "log_format" in capsys.readouterr().err  # lists what exists
