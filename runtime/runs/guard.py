"""The output guard: no command writes into a user's scene or into a folder another kind of run owns.

Every command that writes a folder asks :func:`check_output_folder` first.  An output folder

* may not be, contain or lie inside any of the command's inputs (links resolved), so a careless
  ``--out`` never overwrites the scene it reads (``reconstruct SCENE --out PARENT_OF_SCENE`` would make
  ``OUT/<name>`` the scene itself);
* may not be another scene (MVSNet layout, COLMAP project, folder of photos) that is not one of ours;
* is written only when it is absent, empty, or a folder this project made for the same purpose
  (:mod:`m3vsnet.runtime.runs.ownership`: a run, batch or pseudo-label folder);
* may not lie inside the installed package (its bundled models above all).

Output files (``adapt``'s model) ask :func:`check_output_file`: the same rules of place, and an existing
file is replaced only when the user says so (``--overwrite``).
"""

from __future__ import annotations

import os
from pathlib import Path

from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.runs.ownership import KIND_DESCRIPTIONS, MARKER_FILES, folder_kind, is_empty
from m3vsnet.runtime.sources.inputs import KIND_NAMES, classify


def _resolved(path: Path) -> Path:
    return Path(os.path.realpath(path))


def _within(inner: Path, outer: Path) -> bool:
    return inner == outer or outer in inner.parents


def package_folders() -> list[Path]:
    """The folders of the installed ``m3vsnet`` package (an editable install spreads its subpackages over
    several folders of the source tree), links resolved."""
    import importlib.util

    folders = []
    for name in ("m3vsnet", "m3vsnet.runtime", "m3vsnet.training", "m3vsnet.export", "m3vsnet.fusion"):
        spec = importlib.util.find_spec(name)
        for location in (spec.submodule_search_locations or []) if spec is not None else []:
            folders.append(_resolved(Path(location)))
    return folders


def bundled_models_folder() -> Path:
    """Where the bundled models lie (``m3vsnet/runtime/models``)."""
    return _resolved(Path(__file__).parents[1] / "models")


def check_placement(path: Path, inputs: list[Path] = (), option: str = "--out", hint: str | None = None) -> None:
    """:class:`InputError` when an output at ``path`` would be, contain or lie inside one of ``inputs``
    (links resolved), or lie inside the installed package; writes nothing.  ``hint``: what to suggest
    instead (default: a folder beside the first input)."""
    target = _resolved(path)
    inputs = [Path(p) for p in inputs]
    hint = suggested_output(inputs, option) if hint is None else hint
    for source in inputs:
        source_real = _resolved(source)
        if target == source_real:
            raise InputError(f"{option} is the input {source} itself: its files would be overwritten{hint}", path)
        if _within(source_real, target):
            raise InputError(f"{option} contains the input {source}: the outputs would overwrite it{hint}", path)
        if _within(target, source_real):
            raise InputError(f"{option} lies inside the input {source}: outputs never go into an input{hint}", path)
    models = bundled_models_folder()
    if target.parent == models and target.is_file():
        raise InputError(f"{option} is a bundled model of m3vsnet: the model the commands use by default would "
                         f"be replaced{hint}", path)
    if _within(target, models):
        raise InputError(f"{option} lies in the bundled models' folder ({models}): outputs never go into "
                         f"it{hint}", path)
    package = next((folder for folder in package_folders() if _within(target, folder)), None)
    if package is not None:
        raise InputError(f"{option} lies inside the installed m3vsnet package ({package}): outputs never go "
                         f"into it{hint}", path)


def check_output_file(path: Path, inputs: list[Path] = (), option: str = "--out", replace: bool = False,
                      replace_option: str = "--overwrite") -> None:
    """:class:`InputError` (one line naming ``option``, the file and the reason) unless ``path`` may be
    written as an output file by a command reading ``inputs``: placed as :func:`check_placement` allows,
    not a folder, and, unless ``replace``, not an existing file.  Writes nothing."""
    first = _resolved(Path(inputs[0])) if inputs else None
    hint = f"; give another {option}, e.g. {first.parent / (first.name + path.suffix)}" if first else ""
    check_placement(path, inputs, option, hint)
    if path.is_dir():
        raise InputError(f"{option} is a folder, not a file name", path)
    if (path.exists() or path.is_symlink()) and not replace:
        raise InputError(f"{option} exists: give {replace_option} to replace it, or another {option}", path)


def suggested_output(inputs: list[Path], option: str) -> str:
    """A path to offer instead: beside the first input, named after it."""
    if not inputs:
        return ""
    first = _resolved(inputs[0])
    return f"; give another {option}, e.g. {first.parent / (first.name + '-m3vsnet')}"


def check_output_folder(path: Path, kind: str, inputs: list[Path] = (), option: str = "--out") -> None:
    """:class:`InputError` (one line naming ``option``, the folder and the reason) unless ``path`` may be
    written as an output folder of ``kind`` by a command reading ``inputs``.  Writes nothing."""
    inputs = [Path(p) for p in inputs]
    hint = suggested_output(inputs, option)
    check_placement(path, inputs, option)
    if not path.is_dir() or is_empty(path):
        return
    found = folder_kind(path)
    if found == kind:
        return
    if found is not None:
        raise InputError(f"{option} is {KIND_DESCRIPTIONS[found]} of m3vsnet, not {_article(kind)}; give another "
                         f"folder{hint}", path)
    scene = classify(path)
    if scene is not None:
        raise InputError(f"{option} is {KIND_NAMES.get(scene, 'a scene')}, not an m3vsnet output folder: its files would be "
                         f"overwritten{hint}", path)
    raise InputError(f"{option} is not empty and not an m3vsnet output folder (no {MARKER_FILES[kind]}): its files "
                     f"could be overwritten{hint or '; give a new or empty folder'}", path)


def check_run_of_scene(path: Path, scene: Path, option: str = "--out") -> None:
    """:class:`InputError` when ``path`` is a run folder made from another scene: none of the input files its
    ``settings.json`` records is in ``scene`` with the recorded content.  Writing it would replace that
    scene's depth maps under its fused cloud and report.  Reads a few of the scene's files; writes nothing."""
    from m3vsnet.runtime.runs.fingerprint import file_fingerprint, same_content
    from m3vsnet.runtime.runs.records import read_run_record

    record = read_run_record(path) if path.is_dir() else None
    views = record.get("views") if record else None
    if not isinstance(views, dict):
        return
    named = {key: value for view in views.values() if isinstance(view, dict)
             for key, value in (view.get("inputs") or {}).items() if isinstance(value, dict)}
    if not named:
        return
    for key, recorded in list(named.items())[:32]:
        candidate = scene / key
        try:
            if candidate.stat().st_size == recorded.get("size") and same_content(recorded, file_fingerprint(candidate)):
                return  # a file of this scene: the run folder is this scene's (perhaps out of date)
        except OSError:
            continue
    made = [name for name in ("points.ply", "report.json", "mesh.ply") if (path / name).is_file()]
    beside = f" and its {', '.join(made)}" if made else ""
    raise InputError(f"{option} is the run folder of another scene: none of the files its depth maps were made from "
                     f"(e.g. {next(iter(named))}) is in {scene}; its depth maps{beside} would no longer belong "
                     f"together; give another {option}", path)


def _article(kind: str) -> str:
    return KIND_DESCRIPTIONS[kind].split(" (")[0]
