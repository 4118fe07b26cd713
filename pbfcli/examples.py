"""The example scenes that ship inside the package (the repository's ``configs/``).

Installed, they are package data of ``pbfcli.configs``; in a plain checkout on ``PYTHONPATH``
they are read from ``configs/`` beside the package. ``pbf run dam_break`` and
``pbf examples`` find them by name, so a user needs no copy of the repository.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from .errors import InputError

SCENE_SUFFIXES = (".toml", ".yaml", ".yml")


def examples_folder() -> Path:
    """The folder holding the shipped scenes (``sweeps/`` inside it holds the sweep files)."""
    try:
        folder = Path(str(resources.files("pbfcli.configs")))
    except ModuleNotFoundError:  # a checkout on PYTHONPATH: configs/ is not inside pbfcli/
        folder = Path(__file__).resolve().parents[1] / "configs"
    return folder


def list_examples(kind: str = "scene") -> dict[str, Path]:
    """{name: path} of the shipped scenes (``kind="scene"``) or sweep files (``"sweep"``)."""
    folder = examples_folder() / ("sweeps" if kind == "sweep" else "")
    if not folder.is_dir():
        return {}
    found = (p for p in folder.iterdir() if p.is_file() and p.suffix in SCENE_SUFFIXES)
    return {p.stem: p for p in sorted(found)}


def describe(path: Path) -> str:
    """The first sentence of a scene file's leading comment: what the example shows."""
    words = []
    for line in path.read_text(encoding="utf-8").splitlines():
        text = line.strip()
        if not text.startswith("#"):
            break
        words.append(text.lstrip("#").strip())
    sentence = " ".join(words).split(". ")[0].split("; ")[0].rstrip(".")
    return sentence if len(sentence) <= 90 else sentence[:87].rsplit(" ", 1)[0] + " ..."


def find_example(name: str, kind: str = "scene") -> Path | None:
    """The shipped scene or sweep file called ``name`` (with or without its suffix), if any."""
    if "/" in name or "\\" in name:
        return None
    examples = list_examples(kind)
    stem = Path(name).stem if Path(name).suffix in SCENE_SUFFIXES else name
    path = examples.get(stem)
    if path is None or (Path(name).suffix and Path(name).suffix != path.suffix):
        return None
    return path


def scene_file(name: str | Path, kind: str = "scene") -> Path:
    """``name`` as given when such a file exists, else the shipped example of that name.

    A name that is neither is one line naming what was looked for (exit 2).
    """
    path = Path(name)
    if path.exists():
        return path
    example = find_example(str(name), kind)
    if example is not None:
        return example
    noun = "sweep file" if kind == "sweep" else "scene file"
    names = ", ".join(list_examples(kind)) or "none"
    raise InputError(f"{noun} {str(name)!r} does not exist and is not a shipped example "
                     f"(shipped: {names}; `pbf examples` lists them)")


def example_text(name: str) -> str:
    """The text of the shipped scene or sweep file ``name``."""
    path = find_example(name) or find_example(name, "sweep")
    if path is None:
        names = ", ".join([*list_examples(), *list_examples("sweep")])
        raise InputError(f"example {name!r}: not a shipped example (shipped: {names})")
    return path.read_text(encoding="utf-8")
