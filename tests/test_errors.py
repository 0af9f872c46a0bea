"""Every error drhcc reports as one line derives from DrhccError, which tells the command
line its exit code; each keeps the builtin it stood for."""

from __future__ import annotations

import pytest

from agents.control.params import ParamsError
from agents.errors import DrhccError
from agents.geometry.density import DensityError
from agents.geometry.region import RegionError
from agents.net.protocol import ProtocolError
from faults.plan import FaultPlanError
from faults.remote import RemoteError
from sim.node.waits import StartupError
from sim.world.scenario import ScenarioError


@pytest.mark.parametrize(
    ("error", "builtin", "code"),
    [
        (ScenarioError("x"), ValueError, 2),
        (FaultPlanError("x"), ValueError, 2),
        (RegionError("x"), ValueError, 2),
        (DensityError("x"), ValueError, 2),
        (ParamsError("x"), ValueError, 2),
        (ProtocolError("schema", "x"), ValueError, 1),
        (StartupError("x"), RuntimeError, 1),
        (RemoteError("x"), RuntimeError, 1),
        (RemoteError("x", usage=True), RuntimeError, 2),
    ],
)
def test_errors_share_one_base_and_keep_their_builtin(
    error: DrhccError, builtin: type[Exception], code: int
) -> None:
    assert isinstance(error, DrhccError) and isinstance(error, builtin)
    assert error.exit_code == code


@pytest.mark.parametrize(
    ("error", "code"), [(FaultPlanError("bad plan"), 2), (StartupError("late"), 1)]
)
def test_the_command_line_prints_any_drhcc_error_as_one_line_with_its_code(
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    error: DrhccError,
    code: int,
) -> None:
    import sim.cli.commands.scenarios as scenarios_command
    import sim.cli.main as cli

    def fail(_args: object) -> int:
        raise error

    monkeypatch.setattr(scenarios_command, "run", fail)
    assert cli.main(["scenarios"]) == code
    assert capsys.readouterr().err == f"drhcc: {error}\n"
