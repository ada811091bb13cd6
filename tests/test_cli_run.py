"""Plain ``pipeline run`` command lines read without typer give what typer gives, or go to typer.

:func:`crossbfm.pipeline.cli_run.plain_run_arguments` must agree with typer on every command line
it accepts (the same keyword arguments for the ``run`` command's body) and hand every other one to
typer (``None``), which then prints its own message; its table of options must be typer's
declaration of ``run``.
"""

from __future__ import annotations

import pytest
import typer
from hypothesis import given, settings
from hypothesis import strategies as st

from crossbfm.pipeline import cli_commands
from crossbfm.pipeline.cli_errors import run_cli
from crossbfm.pipeline.cli_run import RUN_OPTIONS, plain_run_arguments


def _typer_arguments(monkeypatch, argv: list[str]) -> tuple[int, dict | None]:
    """(exit code, the keyword arguments typer passed to the run command's body, ``None`` if not called)."""
    called: list[dict] = []
    monkeypatch.setattr(cli_commands, "run_stages", lambda **kwargs: called.append(kwargs))
    code = run_cli(cli_commands.app, argv)
    return code, (called[0] if called else None)


def test_the_table_is_typers_declaration_of_run():
    command = typer.main.get_command(cli_commands.app).commands["run"]
    declared = {
        p.name: (
            tuple(p.opts),
            tuple(p.secondary_opts),
            p.multiple,
            p.default,
            p.type_descriptor.parameter_info.min,
        )
        for p in command.params
    }
    ours = {
        o.name: (
            o.flags,
            (o.negation,) if o.negation else (),
            o.repeated,
            o.default,
            1 if o.kind is int else None,
        )
        for o in RUN_OPTIONS
    }
    assert ours == declared
    kinds = {p.name: p.type_descriptor.annotation for p in command.params}
    for option in RUN_OPTIONS:
        assert kinds[option.name] in (option.kind, list[option.kind], option.kind | None), option


PLAIN = [
    ["run"],
    ["run", "-q"],
    ["run", "--until", "encoder", "-w", "/tmp/ws", "-q"],
    ["run", "--until=label", "--workspace=rel/ws", "--jobs", "2", "--wait"],
    ["run", "-j", "12", "--no-wait", "--nproc", "3", "--executor", "ray", "--ray-address", "host:6379"],
    ["run", "--from", "align", "--force", "retarget", "--force", "label", "--only", "label"],
    ["run", "-s", "ingest.duration_s=60", "--set", "label.fb_steps=5", "-c", "my config.toml"],
    ["run", "--graph", "toy_stages:STAGES", "--set", "source.n_items=3", "-w", "ws", "--quiet"],
    ["run", "--set=a.b=c=d", "--config=x.toml", "--force=ingest"],
]
NOT_PLAIN = [
    [],
    ["status"],
    ["runn"],
    ["-w", "ws", "run"],
    ["run", "--help"],
    ["run", "--until"],
    ["run", "--until", "-q"],
    ["run", "--until="],
    ["run", "-j", "0"],
    ["run", "-j", "-3"],
    ["run", "-j", "two"],
    ["run", "-j", "02"],
    ["run", "-j2"],
    ["run", "-qj", "2"],
    ["run", "--jobs", "2", "--jobs", "3"],
    ["run", "--wait", "--no-wait"],
    ["run", "--wait=yes"],
    ["run", "--unitl", "encoder"],
    ["run", "--", "-q"],
    ["run", "extra"],
    ["run", "--until", "label\n"],
]


@pytest.mark.parametrize("argv", PLAIN, ids=" ".join)
def test_plain_command_lines_give_typers_arguments(monkeypatch, argv):
    code, expected = _typer_arguments(monkeypatch, argv)
    assert code == 0 and expected is not None
    assert plain_run_arguments(argv) == expected


@pytest.mark.parametrize("argv", NOT_PLAIN, ids=" ".join)
def test_other_command_lines_go_to_typer(argv):
    assert plain_run_arguments(argv) is None


_WORDS = [
    "--until", "--until=label", "--from", "--only", "--force", "--jobs", "-j", "--jobs=2", "--wait",
    "--no-wait", "--executor", "--ray-address", "--nproc", "--workspace", "-w", "--config", "-c",
    "--set", "-s", "--graph", "--quiet", "-q", "--help", "--", "-x", "--unknown",
    "label", "ws", "a.b=1", "1", "2", "0", "-3", "two", "", "x y", "/abs/path",
]  # fmt: skip


@settings(max_examples=150, deadline=None)
@given(words=st.lists(st.sampled_from(_WORDS), max_size=6))
def test_any_run_command_line_is_typers_or_goes_to_typer(monkeypatch_module, words):
    argv = ["run", *words]
    plain = plain_run_arguments(argv)
    if plain is not None:
        code, expected = _typer_arguments(monkeypatch_module, argv)
        assert (code, plain) == (0, expected), argv


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as patch:
        yield patch
