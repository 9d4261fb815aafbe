"""The benchmarks' own options reach ``nonrigid bench`` through the ``nonrigid.bench_options`` entry point."""

import inspect

import nonrigid.cli
from benchmarks.contamination import _command
from nonrigid.cli import build_parser


def test_bench_options_come_from_the_benchmarks_package_not_the_core_cli():
    assert "--data-4dmatch" not in inspect.getsource(nonrigid.cli)
    args = build_parser().parse_args(["bench", "--only", "contamination", "--data-4dmatch", "A", "--pairs", "2",
                                      "--docs", "D"])
    assert (args.data_4dmatch, args.pairs, args.docs, args.data_4dlomatch) == ("A", 2, "D", None)


def test_contamination_command_line_round_trips_the_parsed_options():
    argv = ["bench", "--only", "contamination", "--data-4dmatch", "A", "--data-4dlomatch", "B", "--pairs", "2",
            "--cactus-pairs", "1", "--split", "val", "--docs", "D", "--cache", "C"]
    options = vars(build_parser().parse_args(argv))
    command = _command(options).split()
    assert command[0] == "nonrigid"
    assert vars(build_parser().parse_args(command[1:])) | {"func": None} == options | {"func": None}


def test_kept_fit_reads_the_back_ends_choice():
    from benchmarks.options import kept_fit

    assert kept_fit({"diagnostics": {"backend": {"selection": {"chosen": "chamfer"}, "fallback": "chamfer: ..."}}}) == "chamfer"
    assert kept_fit({"diagnostics": {"backend": {"selection": {"chosen": "matched"}, "fallback": None}}}) == "matched"
    assert kept_fit({"diagnostics": {"backend": {"fallback": "chamfer: 3 usable correspondence(s) < 8"}}}) == "fallback"
    assert kept_fit({"diagnostics": {"backend": {"fallback": None}}}) is None
    assert kept_fit({}) is None
