"""Each command accepts only the shared options it reads (nonrigid/cli.py ``_common`` option groups).

argparse rejects an option a command does not declare with exit code 2 and its own message
(``unrecognized arguments: ...``), before any work is done.
"""

from __future__ import annotations

import pytest

from nonrigid.cli import build_parser, main

OUTPUT = ["--out", "o", "--quiet", "--debug"]
CONFIG = ["--config", "c.yaml", "--set", "a.b=1"]
PLUGINS = {"--matcher": "gt", "--pruner": "none", "--backend": "rigid"}

# command -> (its required arguments, the shared options it reads besides --out/--quiet/--debug)
COMMANDS = {
    "run": (["--source", "a.ply", "--target", "b.ply"], ["config", "seed", "device", "plugins"]),
    "eval": (["--data", "d"], ["config", "seed", "device", "plugins"]),
    "demo": ([], ["config", "seed", "device", "plugins"]),
    "bench": ([], ["config", "seed", "device", "plugins"]),
    "train": (["--data", "d"], ["config", "seed", "device"]),
    "filter": (["--data", "d"], []),
    "warp": (["--deformation", "d.pt", "--input", "x.ply"], ["device"]),
    "synth": (["--n", "1"], ["seed"]),
    "convert": (["meshes", "a.ply", "b.ply"], ["seed"]),  # the shared options come before the subcommand
}
GROUPS = {"config": CONFIG, "seed": ["--seed", "3"], "device": ["--device", "cpu"],
          "plugins": [item for pair in PLUGINS.items() for item in pair]}


def _rejects(argv: list[str], option: str, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "unrecognized arguments" in err and option in err, err


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_each_command_accepts_exactly_the_shared_options_it_reads(command, capsys):
    required, groups = COMMANDS[command]
    args = build_parser().parse_args([command, *OUTPUT, *[x for g in groups for x in GROUPS[g]], *required])
    assert (args.out, args.quiet, args.debug) == ("o", True, True)
    for group in sorted(set(GROUPS) - set(groups)):
        values = GROUPS[group]
        for option, value in zip(values[::2], values[1::2]):
            _rejects([command, f"{option}={value}", *required], option, capsys)


def test_filter_with_a_matcher_exits_2_with_argparses_message(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["filter", "--data", str(tmp_path), "--matcher", "gt"])
    assert exc.value.code == 2
    assert "error: unrecognized arguments: --matcher gt" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["synth", "--n", "1", "--out", "o", "--backend", "ndp"],
                                  ["convert", "meshes", "a.ply", "b.ply", "--pruner", "none"],
                                  ["convert", "--set=x=1", "depth", "--src-depth", "a.png", "--tgt-depth", "b.png",
                                   "--intrinsics", "k.txt"],
                                  ["warp", "--deformation", "d.pt", "--input", "x.ply", "--set", "a=1"]])
def test_commands_that_do_not_read_config_reject_it(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "unrecognized arguments" in capsys.readouterr().err


def test_pipeline_commands_still_take_every_shared_option():
    args = build_parser().parse_args(["run", "--pair", "p.npz", "--matcher", "none", "--pruner", "none",
                                      "--backend", "rigid", "--seed", "2", "--device", "cpu", *CONFIG])
    assert (args.matcher, args.pruner, args.backend, args.seed, args.device) == ("none", "none", "rigid", 2, "cpu")
    assert (args.config, args.overrides) == ("c.yaml", ["a.b=1"])


def test_train_help_still_works(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for option in ("--config", "--set", "--seed", "--device", "--out", "--preset", "--data"):
        assert option in out
    assert "--matcher" not in out


def test_convert_subcommands_keep_out_and_seed():
    args = build_parser().parse_args(["convert", "meshes", "a.ply", "b.ply", "--out", "p.npz", "--seed", "4"])
    assert (args.out, args.seed, args.convert_kind) == ("p.npz", 4, "meshes")
