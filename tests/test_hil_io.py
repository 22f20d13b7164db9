"""Rig specs, the NI-DAQmx backend against a fake task, and the UDP rig in the loop."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from servotune.hil.io import open_backend, parse_spec
from servotune.hil.io.base import Calibration, IOBackend
from servotune.hil.io.nidaqmx import NIDAQmxBackend
from servotune.hil.io.virtual import VirtualRig
from servotune.hil.runner import run
from servotune.hil.safety import SafetyConfig
from servotune.models.pneumatic import RIG_CALIBRATION

DT = 0.001


def test_parse_spec():
    assert parse_spec("virtual") == ("virtual", {})
    assert parse_spec("udp://127.0.0.1:5555") == ("udp", {"host": "127.0.0.1", "port": 5555})
    assert parse_spec("udp://h:1?mode=request") == ("udp", {"host": "h", "port": 1,
                                                            "mode": "request"})
    for bad in ("udp://h:1?mode=poll", "udp://h:1?rate=5", "udp://h:1?mode=push&x=1"):
        with pytest.raises(ValueError, match=r"rig: expected udp://HOST:PORT\[\?mode=push"):
            parse_spec(bad)
    assert parse_spec("nidaqmx:Dev1/ai0,Dev1/ao0") == ("nidaqmx", {"ai": "Dev1/ai0",
                                                                    "ao": "Dev1/ao0"})
    for bad in ("", "virt", "udp://127.0.0.1", "udp://:5555", "udp://h:99999",
                "udp://h:1/x", "nidaqmx:Dev1/ai0", "nidaqmx:ai0,ao0", 5):
        with pytest.raises(ValueError, match="rig"):
            parse_spec(bad)


def test_open_backend_builds_each_kind_with_rate_defaults():
    v = open_backend("virtual", rate_hz=500, mode="lockstep", seed=1)
    assert isinstance(v, VirtualRig) and v.dt == pytest.approx(0.002) and v.lockstep
    assert isinstance(v, IOBackend)
    u = open_backend("udp://127.0.0.1:5599", rate_hz=1000)
    assert (u.host, u.port) == ("127.0.0.1", 5599)
    assert u.reply_timeout == pytest.approx(5e-4) and u.link_timeout == pytest.approx(2e-3)
    assert u.mode == "push"
    for spec, kw in (("udp://127.0.0.1:5599?mode=request", {}),
                     ("udp://127.0.0.1:5599", {"mode": "request"})):
        q = open_backend(spec, rate_hz=1000, **kw)
        assert q.mode == "request" and q.link_timeout == pytest.approx(1e-3)
    n = open_backend("nidaqmx:Dev2/ai3,Dev2/ao1", rate_hz=250, task_factory=FakeTask)
    assert (n.ai, n.ao, n.rate_hz) == ("Dev2/ai3", "Dev2/ao1", 250.0)


# ---------------------------------------------------------------- NI-DAQmx, fake task


class _Chans:
    def __init__(self, task):
        self.task = task

    def add_ai_voltage_chan(self, physical_channel, **kw):
        self.task.config.append(("ai", physical_channel, kw))

    def add_ao_voltage_chan(self, physical_channel, **kw):
        self.task.config.append(("ao", physical_channel, kw))


class _Timing:
    def __init__(self, task):
        self.task = task

    def cfg_samp_clk_timing(self, rate, **kw):
        if FakeTask.refuse_hw:
            raise RuntimeError("DaqError -200077: requested value not supported (fake)")
        self.task.config.append(("timing", rate, kw))


class FakeTask:
    """The parts of ``nidaqmx.Task`` the backend uses; an AO write drives ``plant`` and
    an AI read returns its sensor volts (a rig on the bench, minus the bench)."""

    refuse_hw = False
    plant = None
    registry: list[FakeTask] = []

    def __init__(self, name=""):
        self.name = name
        self.config = []
        self.writes = []
        self.started = self.stopped = self.closed = False
        self.ai_channels = self.ao_channels = _Chans(self)
        self.timing = _Timing(self)
        FakeTask.registry.append(self)

    def start(self):
        self.started = True

    def stop(self):
        self.stopped = True

    def close(self):
        self.closed = True

    def read(self, timeout=10.0):
        return FakeTask.plant.volts

    def write(self, v):
        self.writes.append(v)
        FakeTask.plant.command(v)


class BenchPlant:
    """Potentiometer volts follow an integrator of the valve deviation (one step/command)."""

    def __init__(self):
        self.volts = 6.0

    def command(self, v):
        self.volts += 0.001 * (v - 5.0)


@pytest.fixture
def fake_daq():
    FakeTask.refuse_hw = False
    FakeTask.plant = BenchPlant()
    FakeTask.registry = []
    yield FakeTask
    FakeTask.registry = []


CAL = Calibration(gain=1.2, offset=-2.0, v_min=1.5, v_max=10.2, unit="cm")


def test_nidaqmx_channel_configuration_and_hw_timing(fake_daq):
    from nidaqmx.constants import AcquisitionType

    b = NIDAQmxBackend("Dev1/ai0", "Dev1/ao0", calibration=CAL, rate_hz=1000,
                       task_factory=fake_daq)
    b.open()
    ao, ai = fake_daq.registry
    assert ao.config == [("ao", "Dev1/ao0", {"min_val": 0.0, "max_val": 10.0})]
    assert ao.writes == [5.0]  # valve centred before the AI task even exists
    assert ai.config[0] == ("ai", "Dev1/ai0", {"min_val": -10.0, "max_val": 10.0})
    kind, rate, kw = ai.config[1]
    assert kind == "timing" and rate == 1000
    assert kw["sample_mode"] == AcquisitionType.HW_TIMED_SINGLE_POINT
    assert ai.started and b.hw_timed and b.paces_loop
    # scaling: 6 V on the potentiometer = 1.2 * 6 - 2 = 5.2 cm
    np.testing.assert_allclose(b.read(), [5.2])
    b.write(12.0)
    assert ao.writes[-1] == 10.0  # clipped to the AO range
    b.close()
    assert ao.writes[-1] == 5.0 and ai.closed and ao.closed and ai.stopped


def test_nidaqmx_falls_back_to_on_demand_or_refuses(fake_daq):
    fake_daq.refuse_hw = True
    b = NIDAQmxBackend("Dev1/ai0", "Dev1/ao0", task_factory=fake_daq)
    b.open()
    assert not b.hw_timed and not b.paces_loop
    b.close()
    b = NIDAQmxBackend("Dev1/ai0", "Dev1/ao0", task_factory=fake_daq, timing="hw")
    with pytest.raises(ValueError, match="hardware-timed single point not supported"):
        b.open()
    # the failed open released both tasks and left the valve centred
    assert all(t.closed for t in fake_daq.registry[-2:])
    assert fake_daq.registry[-2].writes[-1] == 5.0
    b = NIDAQmxBackend("Dev1/ai0", "Dev1/ao0", task_factory=fake_daq, timing="on-demand")
    b.open()
    assert not b.hw_timed and not any(c[0] == "timing" for c in fake_daq.registry[-1].config)
    b.close()


def test_nidaqmx_safe_state_never_raises(fake_daq):
    b = NIDAQmxBackend("Dev1/ai0", "Dev1/ao0", task_factory=fake_daq)
    b.open()
    ao, ai = fake_daq.registry
    attempts = []

    def broken(v):
        attempts.append(v)
        raise OSError("cable pulled")

    def stuck():
        raise OSError("task wedged")

    ao.write = broken
    ai.stop = stuck
    b.safe_state()
    assert attempts == [5.0]
    b.close()
    # the centring was still attempted and a wedged stop did not keep either task open
    assert attempts == [5.0, 5.0]
    assert ai.closed and ao.closed and b._ai_task is None and b._ao_task is None
    n_tasks = len(fake_daq.registry)
    NIDAQmxBackend("Dev1/ai0", "Dev1/ao0", task_factory=fake_daq).safe_state()  # not open
    assert len(fake_daq.registry) == n_tasks


def test_nidaqmx_argument_errors():
    with pytest.raises(ValueError, match="ai"):
        NIDAQmxBackend("ai0", "Dev1/ao0")
    with pytest.raises(ValueError, match="timing"):
        NIDAQmxBackend("Dev1/ai0", "Dev1/ao0", timing="fast")
    with pytest.raises(ValueError, match="ao_range"):
        NIDAQmxBackend("Dev1/ai0", "Dev1/ao0", ao_range=(5, 5))
    with pytest.raises(ValueError, match="safe_volts"):
        NIDAQmxBackend("Dev1/ai0", "Dev1/ao0", ao_range=(0, 4))


class PI:
    dt = DT

    def __init__(self):
        self.i = 0.0

    def reset(self):
        self.i = 0.0

    def step(self, r, y):
        e = r - y
        self.i += 5.0 * DT * e
        return 4.0 * e + self.i

    def to_dict(self):
        return {"type": "pi"}


def test_runner_closes_the_loop_through_the_fake_card(fake_daq):
    """On-demand timing on the wall clock (the runner's Ticker), 0.3 s: the loop drives the
    bench plant from 5.2 cm to the 6.0 cm set point through the scaling both ways."""
    fake_daq.refuse_hw = True
    b = NIDAQmxBackend("Dev1/ai0", "Dev1/ao0", calibration=CAL, task_factory=fake_daq)
    res = run(PI(), b, np.full(301, 6.0),
              safety=SafetyConfig(frozen_time=0.0, max_missed=10**6))
    assert res.exit_reason == "completed", res.fault
    assert res.y[0] == pytest.approx(5.2)
    # in cm, y+ = y + 1.2 * 0.001 * u per executed tick (the bench plant moves per write,
    # so skipped ticks on a loaded machine do not change this): the same recursion
    y, i = 5.2, 0.0
    for _ in range(res.samples - 1):
        e = 6.0 - y
        i += 5.0 * DT * e
        y += 1.2e-3 * min(max(4.0 * e + i, -5.0), 5.0)
    assert res.y[-1] == pytest.approx(y, abs=1e-9)
    assert abs(res.y[-1] - 6.0) < abs(res.y[0] - 6.0)
    ao = fake_daq.registry[0]
    assert ao.writes[-1] == 5.0 and ao.closed


# ---------------------------------------------------------------- UDP rig server


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def rig_server():
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "servotune.hil.rig.server", "--port",
                             str(port), "--seed", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 30
    from servotune.hil.io.base import LinkLost
    from servotune.hil.rig.client import RigClient

    with RigClient("127.0.0.1", port, timeout=0.2) as c:
        while True:
            try:
                c.read()
                break
            except LinkLost:
                if time.time() > deadline or proc.poll() is not None:
                    proc.kill()
                    pytest.fail(f"rig server did not start: {proc.stderr.read()}")
    yield port, proc
    if proc.poll() is None:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.realtime
@pytest.mark.parametrize("query", ["", pytest.param("?mode=request", marks=pytest.mark.slow)])
def test_udp_rig_in_the_loop_and_link_lost_when_server_dies(rig_server, tmp_path, query):
    from servotune.controllers.pid import PID

    port, proc = rig_server
    pid = PID(1.5, 4.7568, 0.00062219, dt=DT, umin=-5, umax=5)
    res = run(pid, f"udp://127.0.0.1:{port}{query}",
              np.where(np.arange(1001) > 50, 5.5, 5.0), log=tmp_path / "udp.csv")
    assert res.exit_reason in ("completed", "fault"), res.fault
    if res.fault is not None:
        # an overloaded machine starves the server process for > 3 ms: still a safe stop,
        # but only after the link had worked (a broken link would stop within ticks)
        assert res.fault.name in ("overrun", "link_lost")
        assert res.fault.time > 0.05 and np.isfinite(res.y[:50]).mean() > 0.5
    else:
        assert res.samples + res.missed == 1001
        assert abs(res.y[-1] - 5.5) < 0.3
    mode = "request" if query else "push"
    link = res.info["link"]  # the link figures reach the result, its summary and the JSON
    assert link["mode"] == mode and f"udp link ({mode})" in res.summary()
    # the link works: most ticks got a sample. In request mode a READ's answer comes after
    # its half-period wait now and then (beside two busy loops on two cores: 12-32 % of them,
    # a few of them taken late by the next READ), so the bound on the late ones is loose
    assert link["answered"] >= res.samples // 2 and link["lost"] <= link["answered"]
    import json

    assert json.loads(res.summary_path.read_text())["link"]["mode"] == mode
    # now kill the server mid-run: the link-lost path must stop the loop within ms
    import threading

    threading.Timer(0.3, proc.kill).start()
    res = run(PID(1.0, 0.0, 0.0, dt=DT, umin=-5, umax=5), f"udp://127.0.0.1:{port}{query}",
              np.full(2001, 5.0), safety=SafetyConfig(max_missed=1000))
    assert res.fault is not None and res.fault.name == "link_lost", res.fault
    assert res.fault.time < 0.7 and "periods" in res.fault.detail


def test_hw_timed_card_paces_the_loop_with_the_external_clock(fake_daq):
    from servotune.hil.clock import ExternalClock
    from servotune.hil.runner import _choose_clock

    b = NIDAQmxBackend("Dev1/ai0", "Dev1/ao0", calibration=CAL, task_factory=fake_daq)
    b.open()
    assert isinstance(_choose_clock(None, b, DT, 0.0), ExternalClock)
    b.close()
    # the fake card does not block in read(): the loop runs ahead of the software time
    # base, which the external clock never counts as late. A process descheduled for more
    # than a period (a loaded machine) finds samples gone: skipped and counted, as a card
    # would drop them, so every sample is either run or counted
    res = run(PI(), b, np.full(101, 6.0), safety=SafetyConfig(frozen_time=0.0))
    assert res.exit_reason == "completed" and res.samples + res.missed == 101
    assert np.all(res.lateness < DT) and np.median(res.lateness[1:]) == 0.0


def test_virtual_rig_warms_the_plant_without_copying_it():
    class Plant:
        def __init__(self):
            self.warmed, self.steps = [], 0

        def __deepcopy__(self, memo):  # open() must not copy the live plant
            raise AssertionError("the plant was copied")

        def warm_up(self, dt):
            self.warmed.append(dt)

        def reset(self):
            self.steps = 0
            return 5.0

        def step(self, u, dt):
            self.steps += 1
            return u

    plant = Plant()
    rig = VirtualRig(plant, RIG_CALIBRATION, dt=0.002, mode="lockstep")
    rig.open()
    assert plant.warmed == [0.002] and plant.steps == 0
    rig.write(5.5)
    assert plant.steps == 1 and rig.read()[0] == pytest.approx(RIG_CALIBRATION.to_units(5.5))
    rig.close()
