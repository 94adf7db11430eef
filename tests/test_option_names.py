"""One definition per option across the commands: every command's parser is walked, and an option of a
shared group (inference, fusion, output: :mod:`m3vsnet.runtime.cli.options`, :mod:`m3vsnet.fusion.cli_options`)
that a command declares for itself fails; the concepts outside the groups have one spelling; the older
spellings still work (hidden), and ``-v`` / ``-q`` work after the subcommand."""

from __future__ import annotations

import argparse
from collections import defaultdict

import pytest

from m3vsnet.cli import COMMANDS, build_parser, parse
from m3vsnet.fusion.cli_options import FUSION_OPTIONS
from m3vsnet.runtime.cli.options import GROUPS

#: The commands that take each group's options, and which (None: all of them).
GROUP_USERS = {
    "inference": {"infer": None, "reconstruct": None,
                  "pseudo-label": {"--model", "--views", "--max-side", "--depth-sampling", "--threads", "--backend",
                                   "--precision"},
                  "adapt": {"--max-side", "--depth-sampling"}},
    "fusion": {"fuse": None, "reconstruct": {"--preset", "--photometric", "--geo-views", "--voxel"},
               "export-colmap": {"--preset", "--photometric", "--geo-views"},
               "pseudo-label": {"--photometric", "--geo-pixel", "--geo-depth", "--geo-views", "--sources"}},
    "output": {"infer": None, "reconstruct": None, "pseudo-label": None},
}
#: Options spelled like a group's that mean something else in a command: (command, option) -> what.
OWN_MEANING = {
    ("mesh", "--threads"): "Poisson's threads",
    ("quantize", "--threads"): "the calibration's threads",
    ("info", "--sources"): "sources per view of the view selection",
    ("convert", "--sources"): "sources per view of the view selection",
    ("train", "--views"): "views of a training sample", ("adapt", "--views"): "views of a training sample",
    ("train", "--threads"): "torch threads", ("adapt", "--threads"): "torch threads",
    ("train", "--resume"): "continue a training run", ("adapt", "--resume"): "continue an adaptation run",
    ("train", "--max-side"): "a TrainConfig field (0: off; overrides the config file)",
    ("train", "--depth-sampling"): "a TrainConfig field (overrides the config file)",
}

#: concept -> (its one spelling, the spellings it must not have in any command's help); the groups'
#: options (``--views``, ``--sources``, ``--quiet``, ...) are checked by their definition instead.
CONCEPTS = {
    "output path": ("--out", {"--output", "--output-dir", "-o"}),
    "image or input size": ("--size", {"--width", "--height", "--resolution"}),
    "Poisson octree depth": ("--mesh-depth", {"--depth", "--poisson-depth"}),
    "views a synthetic scene renders": ("--rendered-views", {"--synth-views", "--num-rendered"}),
}
#: Old spellings that still work: (command, old argv, new argv), parsed to the same values.
ALIASES = [
    ("train", ["--data", "D", "--out", "O", "--num-views", "4"], ["--data", "D", "--out", "O", "--views", "4"]),
    ("train", ["--data", "D", "--out", "O", "--resolution", "64x32"], ["--data", "D", "--out", "O", "--size", "64x32"]),
    ("train", ["--data", "D", "--out", "O", "--synth-views", "7"],
     ["--data", "D", "--out", "O", "--rendered-views", "7"]),
    ("train", ["--data", "D", "--out", "O", "--no-progress"], ["--data", "D", "--out", "O", "--quiet"]),
    ("infer", ["SCENE", "--out", "R", "--no-progress"], ["SCENE", "--out", "R", "--quiet"]),
    ("infer", ["SCENE", "--out", "R", "--inverse-depth"], ["SCENE", "--out", "R", "--depth-sampling", "inverse"]),
    ("reconstruct", ["--inverse-depth"], ["--depth-sampling", "inverse"]),
    ("adapt", ["SCENE", "--out", "A.onnx", "--no-progress"], ["SCENE", "--out", "A.onnx", "-q"]),
    ("pseudo-label", ["DATA", "--out", "L", "--num-sources", "4", "--no-progress"],
     ["DATA", "--out", "L", "--sources", "4", "--quiet"]),
    ("fuse", ["RUN", "--num-sources", "4"], ["RUN", "--sources", "4"]),
    ("convert", ["COLMAP", "OUT", "--max-sources", "4"], ["COLMAP", "OUT", "--sources", "4"]),
    ("mesh", ["RUN", "--depth", "7"], ["RUN", "--mesh-depth", "7"]),
    ("synth", ["OUT", "--views", "4"], ["OUT", "--rendered-views", "4"]),
    ("synth", ["OUT", "--width", "96", "--height", "64"], ["OUT", "--size", "96x64"]),
    ("fetch-weights", ["vgg16", "--output", "w.pth"], ["vgg16", "--out", "w.pth"]),
]


def command_parsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def shown_options(parser: argparse.ArgumentParser) -> list[tuple[str, argparse.Action]]:
    """Every option string ``--help`` shows, with its action."""
    return [(option, action) for action in parser._actions if action.help != argparse.SUPPRESS
            for option in action.option_strings]


def test_every_command_is_walked():
    assert set(command_parsers()) == set(COMMANDS)


def group_flags() -> dict[str, str]:
    """Option string -> the group that defines it."""
    assert GROUPS["fusion"] is FUSION_OPTIONS
    return {flag: group for group, options in GROUPS.items() for flags, _ in options.values() for flag in flags}


def test_shared_options_come_from_their_groups():
    """Every shown option spelled like a group's option was added by that group (one definition: one dest,
    one type, one default), unless the command gives it a meaning of its own (:data:`OWN_MEANING`)."""
    flags, offences = group_flags(), []
    for name, parser in command_parsers().items():
        for option, action in shown_options(parser):
            group = flags.get(option)
            if group is not None and getattr(action, "option_group", None) != group \
                    and (name, option) not in OWN_MEANING:
                offences.append(f"{name} {option}: declared by the command, not by the {group} option group")
    assert not offences, "\n".join(offences)


def test_the_commands_take_their_groups():
    """The commands of :data:`GROUP_USERS` show the group's options they take, from the group."""
    parsers = command_parsers()
    for group, users in GROUP_USERS.items():
        every = {flag for flags, _ in GROUPS[group].values() for flag in flags if flag.startswith("--")}
        for name, taken in users.items():
            shown = {option for option, action in shown_options(parsers[name])
                     if getattr(action, "option_group", None) == group and option.startswith("--")}
            assert shown == (every if taken is None else taken), f"{name}: {group} options {sorted(shown)}"


def test_a_group_option_has_one_dest_and_one_type_everywhere():
    """The same option string parses to the same dest with the same type in every command that takes it."""
    seen: dict[str, set] = defaultdict(set)
    flags = group_flags()
    for name, parser in command_parsers().items():
        for option, action in shown_options(parser):
            if option in flags and getattr(action, "option_group", None):
                seen[option].add((action.dest, action.type, action.default, tuple(action.choices or ())))
    assert seen and all(len(kinds) == 1 for kinds in seen.values()), {o: k for o, k in seen.items() if len(k) > 1}


def test_no_concept_is_spelled_two_ways():
    offences = []
    seen: dict[str, set[str]] = defaultdict(set)
    for name, parser in command_parsers().items():
        for option, action in shown_options(parser):
            for concept, (spelling, others) in CONCEPTS.items():
                if option in others:
                    offences.append(f"{name} {option}: {concept} is {spelling}")
            seen[option].add(name)
    assert not offences, "\n".join(offences)
    for concept, (spelling, _) in CONCEPTS.items():
        assert seen[spelling], f"no command spells {concept} {spelling}"


def test_one_option_one_meaning_per_dest_within_a_command():
    """Inside a command, one value (dest) is set by one shown option (the others are hidden spellings)."""
    for name, parser in command_parsers().items():
        shown = defaultdict(set)
        for option, action in shown_options(parser):
            if option.startswith("--") and not option.startswith("--no-"):
                shown[action.dest].add(option)
        doubled = {dest: options for dest, options in shown.items() if len(options) > 1}
        assert not doubled, f"{name}: {doubled}"


@pytest.fixture
def paths(tmp_path, monkeypatch) -> dict[str, str]:
    """Inputs that exist (the parsers check them) and outputs that do not, in a folder of their own."""
    monkeypatch.chdir(tmp_path)
    for folder in ("SCENE", "RUN", "DATA", "COLMAP"):
        (tmp_path / folder).mkdir()
    for file in ("M.onnx", "C.pt"):
        (tmp_path / file).write_bytes(b"")
    return {}


@pytest.mark.parametrize("command, old, new", ALIASES, ids=[f"{c}:{next(a for a in o if a.startswith('-'))}"
                                                             for c, o, _ in ALIASES])
def test_old_spellings_still_work_and_are_hidden(paths, command, old, new):
    parser = build_parser()
    before, after = parse(parser, [command, *old]), parse(parser, [command, *new])
    if command == "synth":  # --size, or the older --width and --height: the size the scene is made at
        from m3vsnet.runtime.cli.synth import chosen_size

        assert chosen_size(before) == chosen_size(after)
        for args in (before, after):
            args.size = args.width = args.height = None
    assert {k: v for k, v in vars(before).items() if k != "parser"} == \
           {k: v for k, v in vars(after).items() if k != "parser"}
    spelling = next(a for a in old if a.startswith("-") and a not in new)
    action = command_parsers()[command]._option_string_actions[spelling]
    assert action.help == argparse.SUPPRESS and spelling not in command_parsers()[command].format_usage()


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_verbose_and_quiet_after_the_subcommand(paths, command):
    positional = {"reconstruct": [], "infer": ["SCENE", "--out", "R"], "fuse": ["RUN"], "mesh": ["RUN"], "evaluate": [],
                  "info": ["SCENE"], "convert": ["COLMAP", "OUT"], "synth": ["OUT"],
                  "train": ["--data", "D", "--out", "O"],
                  "adapt": ["SCENE", "--out", "A.onnx"], "pseudo-label": ["DATA", "--out", "L"],
                  "fetch-weights": ["vgg16"], "export": ["C.pt", "--out", "E.onnx"], "quantize": ["M.onnx"],
                  "export-colmap": ["RUN", "WS"]}
    parser = build_parser()
    args = parse(parser, [command, *positional.get(command, []), "-v", "-q"])
    assert args.verbose is True
    assert args.quiet is True
    assert parse(parser, ["-v", command, *positional.get(command, [])]).verbose is True  # before it, as always
    assert parse(parser, [command, *positional.get(command, [])]).verbose is False
