"""The command line as a user meets it: a mistyped command or preset gets a suggestion, every flag
of every command has a help text, every command takes ``--debug``, a stage command accepts the
``--force`` form its own skip message suggests, and ``mqvae plot`` on a missing folder answers in
one line."""

import shutil

import pytest

from mqvae_jax.experiment import cli, export, learning_curves, pipeline as P, train_cli
from mqvae_jax.experiment.errors import EXIT_CODES
from test_run_folders import _err, build_finished_run

STAGES = ("collect", "train-vae", "analyze", "train-world", "evaluate", "report")


def _parsers():
    yield "run", P._parser("mqvae run", None)
    for s in STAGES:
        yield s, P._parser(f"mqvae {s}", s)
    yield "train", train_cli.build_parser()
    yield "export", export.build_parser()
    yield "plot", learning_curves.build_plot_parser()


def test_every_command_has_a_parser_here():
    assert {name for name, _ in _parsers()} == set(cli.COMMANDS)


@pytest.mark.parametrize("name, parser", list(_parsers()), ids=[n for n, _ in _parsers()])
def test_every_flag_has_help_and_every_command_takes_debug(name, parser):
    undocumented = [a.option_strings or [a.dest] for a in parser._actions
                    if a.dest != "help" and not (a.help or "").strip()]
    assert not undocumented, f"mqvae {name}: no help for {undocumented}"
    assert "--debug" in parser._option_string_actions, f"mqvae {name} has no --debug"


def test_a_mistyped_command_is_refused_with_a_suggestion(capsys):
    assert cli.main(["rn"]) == 2
    assert capsys.readouterr().err.splitlines()[0] == "mqvae: error: unknown command 'rn' (did you mean 'run'?)"
    assert cli.main(["xyzzy"]) == 2
    assert capsys.readouterr().err.splitlines()[0] == "mqvae: error: unknown command 'xyzzy'"


def test_a_mistyped_preset_and_task_get_suggestions(capsys):
    with pytest.raises(SystemExit) as e:
        P.run_main(["stretch-reach", "--preset", "quik", "--out", "x"])
    assert e.value.code == 2 and capsys.readouterr().err.rstrip().endswith("(did you mean 'quick'?)")
    with pytest.raises(SystemExit):
        P.run_main(["strech-reach", "--preset", "quick", "--out", "x"])
    assert capsys.readouterr().err.rstrip().endswith("(did you mean 'stretch-reach'?)")


def test_a_stage_command_takes_the_force_form_its_skip_message_names(tmp_path_factory, tmp_path, capsys):
    run = shutil.copytree(build_finished_run(tmp_path_factory), tmp_path / "RUN")
    capsys.readouterr()
    assert P.report_main(["--out", str(run)]) == 0
    said = capsys.readouterr().err
    assert "skipped; --force report reruns" in said, said
    assert P.report_main(["--out", str(run), "--no-progress", "--force", "report"]) == 0  # the form it names
    assert P.report_main(["--out", str(run), "--no-progress", "--force"]) == 0  # and the bare one
    with pytest.raises(SystemExit) as e:  # another stage's name is not this command's to rerun
        P.report_main(["--out", str(run), "--force", "analyze"])
    assert e.value.code == 2


def test_plot_on_a_missing_folder_is_one_line_and_a_config_exit(tmp_path, capsys):
    missing = tmp_path / "nope"
    assert learning_curves.plot_main([str(missing), "--out", str(tmp_path / "c.png")]) == EXIT_CODES["config"]
    assert _err(capsys).startswith(f"mqvae plot: error: runs: {missing} is not a folder")
    assert not (tmp_path / "c.png").exists()
    with pytest.raises(Exception):  # --debug: the traceback's exception instead of the line
        learning_curves.plot_main([str(missing), "--out", str(tmp_path / "c.png"), "--debug"])
