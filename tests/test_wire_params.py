"""Controller parameters follow one set of rules, from a TOML file or off the wire: an
agent refuses a bad scenario from the simulator with one line naming the key, and the
simulator reports its robots as failed to start at once instead of waiting them out."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from agents.control.params import ControllerParams, ParamsError
from agents.net import protocol
from agents.net.bus import Bus, make_config
from sim.launch.launcher import Launch, free_port, run_zenoh
from sim.node.config import SimConfig
from sim.node.simulator import scenario_message
from sim.node.waits import StartupError
from sim.world.scenario import Scenario, load_scenario
from tests.processes import pid_gone

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "paper-lqr-3-near"  # 3 robots, horizon 5

#: (field, bad value, what the refusal must name)
BAD = [
    ("horizon", 1, "params.horizon"),
    ("update_every", 5, "params.update_every"),  # = the scenario's horizon
    ("xi", -1.0, "params.xi"),
    ("kappa", math.nan, "params.kappa"),
]


def _bad(field: str, value: Any) -> Scenario:
    """The small scenario with one parameter made bad after loading."""
    sc = load_scenario(SCENARIO)
    return dataclasses.replace(sc, params=dataclasses.replace(sc.params, **{field: value}))


# --- the rules --------------------------------------------------------------------------


def test_from_mapping_keeps_defaults_and_round_trips() -> None:
    """An empty mapping gives the defaults; asdict of any valid params reads back equal."""
    assert ControllerParams.from_mapping({}) == ControllerParams()
    params = load_scenario(SCENARIO).params
    assert ControllerParams.from_mapping(dataclasses.asdict(params), "params.") == params
    inf = ControllerParams.from_mapping({"kappa": math.inf, "eps": math.inf, "xi": 2})
    assert math.isinf(inf.kappa) and math.isinf(inf.eps) and inf.xi == 2.0


@pytest.mark.parametrize(
    ("raw", "says"),
    [
        ({"kind": "pid"}, "p.kind: unknown controller 'pid'"),
        ({"kind": 3}, "p.kind: unknown controller 3"),
        ({"qp_form": "banded"}, "p.qp_form: unknown form 'banded'"),
        ({"xi": -1.0}, "p.xi: must be positive, got -1"),
        ({"eta": 0}, "p.eta: must be positive, got 0"),
        ({"sigma": math.nan}, "p.sigma: must be finite, got nan"),
        ({"kappa": math.nan}, "p.kappa: must be a number or inf, got nan"),
        ({"kappa": -math.inf}, "p.kappa: must be positive, got -inf"),
        ({"u_max": math.inf}, "p.u_max: must be finite, got inf (only p.kappa and p.eps"),
        ({"dt": math.inf}, "p.dt: must be finite"),
        ({"dt": 0.0}, "p.dt: must be positive"),
        ({"lloyd_gain": True}, "p.lloyd_gain: must be a number, got a boolean"),
        ({"xi": "1.0"}, "p.xi: must be a number, got a string"),
        ({"horizon": 1}, "p.horizon: must be at least 2 steps, got 1"),
        ({"horizon": 10.0}, "p.horizon: must be an integer, got a number"),
        ({"horizon": True}, "p.horizon: must be an integer, got a boolean"),
        ({"update_every": 0}, "p.update_every: must satisfy 1 <= update_every < horizon"),
        ({"horizon": 4, "update_every": 4}, "p.update_every: must satisfy"),
        ({"update_every": 1.5}, "p.update_every: must be an integer"),
        ({"gain": 1.0}, "p.gain: unknown key (known: "),
    ],
)
def test_from_mapping_refuses_naming_the_key(raw: dict[str, Any], says: str) -> None:
    """Every rule refuses with a ParamsError whose message starts with the key's name."""
    with pytest.raises(ParamsError) as err:
        ControllerParams.from_mapping(raw, "p.")
    assert str(err.value).startswith(says), str(err.value)


def test_from_mapping_names_each_key_by_its_own_prefix() -> None:
    """A per-key prefix (the TOML's [controller] and [timing] tables) names each key's own
    table, also in the hint that refers to another key."""
    where = {"horizon": "timing.", "update_every": "timing.", "xi": "controller."}
    with pytest.raises(ParamsError, match=r"^timing\.update_every: .*raise timing\.horizon"):
        ControllerParams.from_mapping({"horizon": 3, "update_every": 3}, where)
    with pytest.raises(ParamsError, match=r"^controller\.xi:"):
        ControllerParams.from_mapping({"xi": -2.0}, where)


def test_stale_limit_and_step_timeout_are_checked_where_received() -> None:
    """A scenario message with a step timeout <= 0 or a negative staleness limit is
    refused by the agent's setup, naming the field."""
    from agents.hearing.setup import setup_from_message

    sc = load_scenario(SCENARIO)
    setup = setup_from_message(protocol.decode("scenario", scenario_message(sc, "w", 0.5)))
    assert setup.params == sc.params and setup.step_timeout == 0.5
    for raw, says in [
        (scenario_message(sc, "w", 0.0), "step_timeout"),
        (scenario_message(sc, "w", -1.0), "step_timeout"),
        (scenario_message(sc, "w", 0.5, stale_limit=-1), "stale_limit"),
    ]:
        with pytest.raises(protocol.ProtocolError, match=says):
            setup_from_message(protocol.decode("scenario", raw))


# --- over the wire ----------------------------------------------------------------------


@pytest.mark.parametrize(("field", "value", "key"), BAD, ids=[b[0] for b in BAD])
def test_an_agent_refuses_bad_params_from_the_simulator(field: str, value: Any, key: str) -> None:
    """A real agent process, served a scenario with one bad parameter on a real router,
    exits non-zero with one line on stderr that names the key."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    swarm = f"wire-{field.replace('_', '-')}"
    with Bus(make_config("router", listen=[endpoint])) as bus:
        bus.serve(
            protocol.key(swarm, "sim", "scenario"),
            scenario_message(_bad(field, value), swarm, 0.5),
        )
        out = subprocess.run(
            [sys.executable, "-m", "agents.node", "--id", "0"]
            + ["--connect", endpoint, "--swarm", swarm],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=90,
            check=False,
        )
    lines = out.stderr.splitlines()
    assert out.returncode != 0
    assert len(lines) == 1 and key in lines[0], out.stderr


def test_a_run_whose_agents_refuse_the_scenario_fails_to_start_at_once(tmp_path: Path) -> None:
    """run_zenoh with params made bad after loading: every agent refuses the scenario, and
    the simulator raises StartupError naming the robots, the exit code and the agents'
    last log line, long before the start-up timeout; no agent is left behind."""
    pids: list[int] = []
    t0 = time.monotonic()
    with pytest.raises(StartupError) as err:
        run_zenoh(
            SimConfig(_bad("horizon", 1), swarm="wire-run"),
            Launch(tmp_path, on_started=pids.extend),
        )
    elapsed = time.monotonic() - t0
    message = str(err.value)
    assert elapsed < 60.0, elapsed
    # raised as soon as one agent is found dead: those that died by then are named
    assert message.startswith("robots [") and "failed to start" in message, message
    assert "exited with code 1" in message and "params.horizon" in message, message
    assert "\n" not in message
    assert len(pids) == 3 and all(pid_gone(pid, 5.0) for pid in pids)


def test_drhcc_run_prints_the_failed_start_as_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``drhcc run`` reports robots that failed to start as one line and exits non-zero."""
    import sim.cli.commands.run as run_command
    import sim.cli.main as cli

    bad = _bad("xi", -1.0)
    monkeypatch.setattr(run_command, "load_scenario", lambda *_a, **_k: bad)
    code = cli.main(["run", SCENARIO, "--out", str(tmp_path), "--swarm", "wire-cli"])
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert code != 0
    assert last.startswith("drhcc: robots [") and "failed to start" in last, last
    assert "params.xi" in last
