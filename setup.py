"""Bundle the examples and the documentation into the installed package.

Everything else is in pyproject.toml. The examples (``examples/*.toml``) and the format
documentation (``docs/*.md``) live at the top of the repository, where the README's commands
use them; building the package copies them to ``roboloc/_bundled/`` so that an installed
copy has them too (``roboloc examples``, ``roboloc docs``).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
BUNDLED = {"examples": "*.toml", "docs": "*.md"}


class BuildWithBundle(build_py):
    """build_py that also copies the examples and docs into the built package."""

    def run(self) -> None:
        super().run()
        for folder, pattern in BUNDLED.items():
            target = Path(self.build_lib) / "roboloc" / "_bundled" / folder
            target.mkdir(parents=True, exist_ok=True)
            for src in sorted((HERE / folder).glob(pattern)):
                shutil.copy2(src, target / src.name)


setup(cmdclass={"build_py": BuildWithBundle})
