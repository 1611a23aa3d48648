"""The compiled simulated Omni and surgeon's hand against the references (``sim.omni``), in closed loop.

The study's rig runs twice on the same seed, once with the compiled leader core and Omni and once
with the numpy ones: every stylus reading and every sample sent agree to 1e-12, through engaging,
steering, clutching to re-centre (a small workspace), the fingers' roll, and the scripted "line"
hand."""

from __future__ import annotations

import numpy as np
import pytest

import study.rigs
from common.config import load_config
from common.modes import Mode
from sim.omni import OmniOperator, SimOmni
from sim.omni_compiled import CompiledOmniOperator, CompiledSimOmni, tremor_at
from sim.surgeon import Tremor


def _run(overrides, seconds: float):
    rig = study.rigs.NodeRig(load_config(overrides), Mode.ADAPTIVE_TELEOPERATION)
    trace = []
    while rig.t < seconds:
        rig.step()
        if rig.leader.last_input is not None:
            trace.append((rig.leader.last_input[1], rig.leader.last_output.servo))
    return rig, trace


def _references(monkeypatch) -> None:
    import leader.core
    import sim.omni

    core, omni = leader.core.make_leader_core, sim.omni.make_sim_omni
    monkeypatch.setattr(leader.core, "make_leader_core", lambda *a, **k: core(*a, **k, reference=True))
    monkeypatch.setattr(sim.omni, "make_sim_omni", lambda *a, **k: omni(*a, **k, reference=True))


@pytest.mark.slow  # (seconds of closed-loop runs: CI's full suite runs it, the quick loop does not)
@pytest.mark.parametrize("overrides", [
    [], ["sim.omni.workspace_m=[0.03, 0.03, 0.03]"],  # clutches to re-centre
    ["sim.operator.task=line", "sim.operator.line_m=[0.01, 0.005, 0]"],
])  # fmt: skip
def test_the_compiled_omni_reads_and_the_leader_sends_what_the_references_do(overrides, monkeypatch):
    compiled_rig, compiled = _run(overrides, 2.5)
    _references(monkeypatch)
    reference_rig, reference = _run(overrides, 2.5)
    assert type(compiled_rig.leader.device) is CompiledSimOmni and type(reference_rig.leader.device) is SimOmni
    assert type(reference_rig.operator) is OmniOperator and type(compiled_rig.operator) is CompiledOmniOperator
    assert len(compiled) == len(reference) > 2000
    for k, ((a, sa), (b, sb)) in enumerate(zip(reference, compiled)):
        assert (a.engage, a.clutch, a.t) == (b.engage, b.clutch, b.t), k
        np.testing.assert_allclose(b.p_device, a.p_device, rtol=0, atol=1e-12, err_msg=str(k))
        np.testing.assert_allclose(b.R_device, a.R_device, rtol=0, atol=1e-12, err_msg=str(k))
        assert (sa.engaged, sa.epoch, sa.seq) == (sb.engaged, sb.epoch, sb.seq), k
        np.testing.assert_allclose(sb.cp + sb.cr, sa.cp + sa.cr, rtol=0, atol=1e-12, err_msg=str(k))
    engaged = sum(s.engaged for _, s in compiled)
    assert engaged > 1000  # the surgeon engaged and steered
    if "sim.omni.workspace_m=[0.03, 0.03, 0.03]" in overrides:
        assert any(sample.clutch for sample, _ in compiled)


def test_the_compiled_tremor_is_numpy_s():
    tremor = Tremor(1.8e-4, (8.0, 12.0), np.random.default_rng(3))
    out = np.empty(3)
    for t in np.random.default_rng(4).uniform(0, 600, size=2000):
        tremor_at(tremor.freq, tremor.phase, tremor.amplitude, float(t), out)
        np.testing.assert_allclose(out, tremor.at(t), rtol=0, atol=1e-15)
