"""Every ``mqvae ...`` command in README.md and docs/*.md parses with the real argument parsers
(nothing runs), its ``--set`` keys exist in the config with values of their type, and the training
example of docs/pipeline.md runs.

Synopsis lines are expanded: ``[...]`` kept, ``a|b`` tried one alternative at a time, ``...``
dropped, placeholders (TASK, N, E, STAGE) given a value. Removing a documented flag from a
parser, or documenting one that does not exist, fails here.
"""

from __future__ import annotations

import itertools
import re
import shlex
from pathlib import Path

import pytest

from mqvae_jax.experiment import cli, config as C, export, figures, pipeline as P, presets as PR, train_cli

from _examples import example

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "docs").glob("*/*.md"))]
DOCS = [p for p in DOCS if p.name != "report.md"]  # generated run reports quote the commands that made them
PLACEHOLDERS = {"TASK": "stretch-reach", "N": "2", "E": "3", "STAGE": "report"}
SYNOPSIS_OVERRIDES = {"key=value", "KEY=VALUE"}


def parser_for(command: str):
    """The real parser behind ``mqvae COMMAND`` (cli.COMMANDS names the function it runs)."""
    module, func, _ = cli.COMMANDS[command]
    if func == "cli_main":
        return train_cli.build_parser()
    if func == "plot_main":
        return figures.build_plot_parser()
    if command == "export":
        return export.build_parser()
    stage = None if command == "run" else command
    return P._parser("mqvae run" if stage is None else f"mqvae {stage}", stage)


def documented_commands() -> list[tuple[str, str]]:
    """``(where, command line)`` of every ``mqvae`` command in code blocks and inline code."""
    out = []
    for path in DOCS:
        text = path.read_text()
        spans = re.findall(r"```[^\n]*\n(.*?)```", text, flags=re.S)
        inline = re.findall(r"`([^`\n]+)`", re.sub(r"```.*?```", "", text, flags=re.S))
        for chunk in [ln for block in spans for ln in block.splitlines()] + inline:
            for part in chunk.split("&&"):
                part = part.strip()
                m = re.match(r"mqvae\s+([a-z][a-z-]*)(\s|$)", part)
                if m:  # "mqvae run: error: ..." (quoted output) does not match
                    out.append((f"{path.relative_to(ROOT)}", part))
    return out


def expand(line: str) -> list[list[str]]:
    """The argv lists a documented command line stands for (after ``mqvae``)."""
    line = re.sub(r"\s{2,}\(.*\)\s*$", "", line)  # trailing prose "(the stages alone, ...)"
    line = line.replace("[", " ").replace("]", " ").replace("...", " ")
    tokens = shlex.split(line)[1:]
    if "|" in tokens:  # "mqvae collect | train-vae | ...": a list of command names
        return [[t] for t in tokens if t != "|"]
    tokens = [PLACEHOLDERS.get(t, t) for t in tokens]
    tokens = [re.sub(r"=([A-Z]+)$", lambda m: "=" + PLACEHOLDERS.get(m[1], m[1]), t) for t in tokens]  # key=N
    choices = [t.split("|") if "|" in t else [t] for t in tokens]
    return [list(c) for c in itertools.islice(itertools.product(*choices), 64)]


COMMANDS = documented_commands()


def test_the_docs_hold_commands_to_check():
    names = {shlex.split(c)[1] for _, c in COMMANDS}
    assert {"run", "collect", "train", "plot"} <= names, names


@pytest.mark.parametrize("where, line", COMMANDS, ids=[f"{w}:{c[:50]}" for w, c in COMMANDS])
def test_documented_command_parses(where, line):
    for argv in expand(line):
        name, rest = argv[0], argv[1:]
        assert name in cli.COMMANDS, f"{where}: `{line}`: no command {name!r}"
        if not rest:
            continue  # the command's name alone, as prose mentions it
        parser = parser_for(name)
        if all(t.startswith("--") for t in rest):  # prose naming a flag: `mqvae run --set`
            missing = [t for t in rest if t not in parser._option_string_actions]
            assert not missing, f"{where}: `{line}`: {name} has no option {missing}"
            continue
        try:
            args = parser.parse_args(rest)
        except SystemExit:
            pytest.fail(f"{where}: `{line}` does not parse (argv {rest})")
        sets = [s for s in (getattr(args, "overrides", None) or []) if s not in SYNOPSIS_OVERRIDES]
        if sets and name != "train":  # the keys must exist in the run config
            task = args.task or "stretch-reach"
            C.apply_overrides(PR.make_config(task, args.preset or "quick"), sets)  # keys and types, no files


def test_the_check_fails_for_a_flag_the_parser_lacks():
    """The property the test relies on: an undocumented flag is refused by the real parser."""
    with pytest.raises(SystemExit):
        parser_for("collect").parse_args(["stretch-reach", "--preset", "quick", "--out", "d", "--seed", "0"])


def test_one_seed_moves_every_stream_and_collect_seed_only_the_dataset():
    cfg = PR.make_config("stretch-reach", "quick")
    moved = C.apply_overrides(cfg, ["seed=3"])
    assert C.run_seed(moved, "collect") == C.run_seed(cfg, "collect") + 3
    assert C.run_seed(moved, "evaluate") == C.run_seed(cfg, "evaluate") + 3
    data_only = C.apply_overrides(cfg, ["collect.seed=2"])
    assert C.run_seed(data_only, "collect") == C.run_seed(cfg, "collect") + 2
    assert all(C.run_seed(data_only, p) == C.run_seed(cfg, p) for p in C.SEED_OFFSETS if p != "collect")


@pytest.mark.slow
def test_the_documented_training_example_runs_on_tiny_data(tmp_path, monkeypatch):
    """docs/pipeline.md's example as written, in a folder where ``runs/quick/collect/dataset`` is a
    tiny dataset."""
    from mqvae_jax.core.data import save_dataset, synthetic_dataset

    monkeypatch.chdir(tmp_path)
    save_dataset(tmp_path / "runs/quick/collect/dataset", {s: synthetic_dataset(n, vec_dim=4, seed=i) for i, (s, n) in
                                                                  enumerate((("train", 64), ("val", 16), ("test", 16)))},
                 {"task": "stretch-reach", "vec_names": ["y", "z", "vy", "vz"]})
    namespace: dict = {}
    exec(compile(example("train-vae", "docs/pipeline.md"), "docs/pipeline.md", "exec"), namespace)
    assert (tmp_path / "runs/my_qvae/median").is_dir()
    assert namespace["z_mean"].shape == (16, 30)
