"""The repository's own promises: CI runs the README's test command, as written, in a fresh environment."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
INSTALL = re.compile(r"^bash scripts/install\.sh (?P<env>\S+) ")


def _test_command_lines(lines: list[str], where: str) -> str:
    found = [line.strip() for line in lines if "install.sh" in line and "pytest" in line]
    assert len(found) == 1, f"{where}: expected one test command (install.sh ... pytest), found {found}"
    return found[0]


def readme_test_command() -> str:
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"^```bash\n(.*?)^```", text, flags=re.M | re.S)
    return _test_command_lines([line for block in blocks for line in block.splitlines()], "README.md bash blocks")


def ci_lines() -> list[str]:
    return [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if not line.lstrip().startswith("#")]


def env_folder(command: str, where: str) -> str:
    match = INSTALL.match(command)
    assert match, f"{where}: the test command does not start with 'bash scripts/install.sh ENV ': {command}"
    return match["env"]


def with_env(command: str, old: str, new: str) -> str:
    """``command`` with the environment folder ``old`` (a whole word or a path's first part) renamed ``new``."""
    return re.sub(rf"(?<![\w./-]){re.escape(old)}(?=/|\s|$)", new, command)


def test_ci_runs_the_readme_test_command_verbatim_but_for_the_env_folder():
    readme = readme_test_command()
    ci = _test_command_lines(ci_lines(), ".ci/run")
    readme_env, ci_env = env_folder(readme, "README.md"), env_folder(ci, ".ci/run")
    assert with_env(readme, readme_env, ci_env) == ci, f"README.md and .ci/run differ:\n  {readme}\n  {ci}"


def test_the_test_command_needs_no_activated_environment():
    readme = readme_test_command()
    env = env_folder(readme, "README.md")
    words = shlex.split(readme)
    runner = words[words.index("&&") + 1:]
    assert runner[:3] == [f"{env}/bin/python", "-m", "pytest"], f"pytest is not run by {env}/bin/python: {readme}"
    assert "activate" not in readme


def test_ci_starts_from_a_fresh_environment_and_activates_nothing():
    lines = [line.strip() for line in ci_lines() if line.strip()]
    command = _test_command_lines(lines, ".ci/run")
    env = env_folder(command, ".ci/run")
    assert not [line for line in lines if "activate" in line], ".ci/run activates an environment"
    assert any(line.startswith("export CROSSBFM_SHARED=") for line in lines), ".ci/run does not set CROSSBFM_SHARED"
    assert f"rm -rf {env}" in lines, f".ci/run does not remove {env} first"
    assert lines.index(f"rm -rf {env}") < lines.index(command) == len(lines) - 1, \
        f".ci/run must remove {env}, then end with the test command (its exit status is the script's)"


def test_the_installed_mujoco_package_is_one_distribution_on_the_pinned_line():
    # A second distribution writing into the `mujoco` folder (mjviser >= 0.0.17 asks for
    # mujoco-core 4.x) leaves 3.11's files and the other version's mixed, whichever came last.
    from importlib import metadata

    import mujoco

    writers = sorted(
        {dist.metadata["Name"] for dist in metadata.distributions() for file in dist.files or () if file.parts[0] == "mujoco"}
    )
    assert writers == ["mujoco"], f"distributions installing files into mujoco/: {writers}"
    pinned = next(line for line in (ROOT / "scripts" / "constraints.txt").read_text().splitlines() if line.startswith("mujoco~="))
    line = pinned.removeprefix("mujoco~=").rsplit(".", 1)[0]  # mujoco~=3.11.0: the 3.11 line
    assert mujoco.__version__.startswith(f"{line}.") and mujoco.mj_versionString() == mujoco.__version__
