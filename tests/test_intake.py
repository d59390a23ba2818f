"""The supervisor's intake (rig.supervisor.intake), pure: what arrives on the rig's keys is
decoded strictly and bounded, judged by its source, and cross-checked against the rest before it
is the run's. The recomputed metrics are compared with the controller's own kernel's
(rig.control.trace.trial_metrics), bit for bit."""

import math

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rig import messages as m
from rig.channels import CHANNELS
from rig.control.trace import Layout, metric_fields, trial_metrics
from rig.supervisor.intake import Intake, Rejected, TelemetryMismatchError, TrialCheck, decode
from tests.rig_helpers import emulator_status as idle_status

PAPER_LAYOUT = Layout(2, 2)
E1, E2 = range(PAPER_LAYOUT.offset("e"), PAPER_LAYOUT.offset("e") + 2)
F1, F2 = range(PAPER_LAYOUT.offset("F"), PAPER_LAYOUT.offset("F") + 2)
T1, T2 = range(PAPER_LAYOUT.offset("tau"), PAPER_LAYOUT.offset("tau") + 2)

CTL, EMU = "c0ffee" * 5 + "01", "e0e0e0" * 5 + "02"
TIMING = m.TimingStats(0, 0.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0, "none")


def intake() -> Intake:
    i = Intake(joints=2, task_axes=2)
    assert i.claimed("controller", CTL) == []
    assert i.claimed("emulator", EMU) == []
    assert i.settle() == []
    return i


def sample(seq: int, k: int, e=(0.1, -0.2), iteration=2, attempt=0, F=(1.0, 2.0), tau=(3.0, -4.0)):
    z = (0.0, 0.0)
    return m.ControllerSample(
        seq=seq,
        rig_time=k * 1e-3,
        iteration=iteration,
        attempt=attempt,
        k=k,
        t=k * 1e-3,
        q=z,
        qd=z,
        x=z,
        xd=z,
        e=e,
        ed=z,
        F=F,
        tau=tau,
        H=z,
    )


def summary(iteration=2, attempt=0, samples=0, **metrics):
    z = (0.0, 0.0)
    fields = {"max_e": z, "rms_e": z, "max_F": z, "max_tau": z, **metrics}
    return m.IterationSummary(
        iteration=iteration,
        attempt=attempt,
        samples=samples,
        aborted=False,
        fault="",
        fault_ns=0,
        kp=(1.0, 1.0),
        kd=(1.0, 1.0),
        rig_time=1.0,
        clock="lockstep",
        timing=TIMING,
        **fields,
    )


class Stream:
    """The controller's and the emulator's publishers: a source sequence number per key."""

    def __init__(self, intake: Intake) -> None:
        self.intake = intake
        self.sn: dict[str, int] = {}

    def put(self, suffix: str, msg: object, zid: str = CTL):
        sn = self.sn.get(suffix, 0)
        self.sn[suffix] = sn + 1
        payload = msg if isinstance(msg, bytes) else m.encode(msg)
        return self.intake.admit(suffix, payload, (zid, sn))


# --- the malformed puts: named, never raised ---------------------------------------------


@pytest.mark.parametrize(
    ("suffix", "payload", "named"),
    [
        ("controller/sample", b"not json", "not JSON"),
        ("controller/iteration", b"not json", "not JSON"),
        ("controller/event", b"[1, 2]", "not a ControllerEvent"),
        ("emulator/status", b'{"rig_time": 1e300}', "not a EmulatorStatus"),
        ("emulator/truth", b'{"rig_time": 1e12}', "not a EmulatorTruth"),
        ("controller/sample", b"\xff\xfe" * 100, "not JSON"),
        ("controller/elsewhere", b"{}", "not a channel of the rig"),
        ("controller/sample", b" " * (1 << 17), "bytes, more than"),
    ],
)
def test_a_malformed_message_is_rejected_and_named(suffix, payload, named):
    got = intake().admit(suffix, payload, (CTL, 0))
    assert isinstance(got, Rejected) and named in got.reason, got


def test_a_rig_time_the_file_cannot_hold_is_out_of_range():
    big = msgspec.structs.replace(sample(1, 0), rig_time=1e12)
    got = intake().admit("controller/sample", m.encode(big), (CTL, 0))
    assert isinstance(got, Rejected) and "rig_time = 1e+12 s" in got.reason, got
    truth = m.EmulatorTruth(
        seq=1,
        rig_time=1e300,
        t=0.0,
        k=0,
        q=(0.0, 0.0),
        qd=(0.0, 0.0),
        tau=(0.0, 0.0),
        payload=0.0,
        disturbance=False,
        friction=False,
    )
    assert isinstance(intake().admit("emulator/truth", m.encode(truth), (EMU, 0)), Rejected)


def test_vector_lengths_follow_the_arm_not_a_fixed_two():
    """Decoded against a three-joint arm, a two-axis sample's joint-space fields are out of range;
    the same check passes a sample whose lengths are the arm's (the Struct's Pair notwithstanding,
    the check itself counts)."""
    payload = m.encode(sample(1, 0))
    with pytest.raises(ValueError, match="q has 2 values for 3 joints"):
        decode("controller/sample", payload, joints=3, task_axes=2)
    with pytest.raises(ValueError, match="has 2 values for 1 task axes"):
        decode("controller/sample", payload, joints=2, task_axes=1)
    assert decode("controller/sample", payload, joints=2, task_axes=2) == sample(1, 0)


def test_negative_counts_are_out_of_range():
    with pytest.raises(ValueError, match="k = -1"):
        decode("controller/sample", m.encode(msgspec.structs.replace(sample(1, 0), k=-1)), 2, 2)


@settings(max_examples=300, deadline=None)
@given(suffix=st.sampled_from([c.suffix for c in CHANNELS]), payload=st.binary(max_size=300))
def test_no_payload_raises_anything_but_rejection(suffix, payload):
    got = intake().admit(suffix, payload, (CTL if suffix.startswith("controller") else EMU, 0))
    assert isinstance(got, Rejected | msgspec.Struct)


# --- provenance ------------------------------------------------------------------------------------


def test_messages_not_from_the_claimed_publisher_are_foreign():
    i = intake()
    status = m.ControllerEvent(rig_time=1.0, level="info", text="hello")
    none = i.admit("controller/event", m.encode(status), None)
    other = i.admit("controller/event", m.encode(status), ("1234", 0))
    emulators = i.admit(
        "controller/event", m.encode(status), (EMU, 0)
    )  # the emulator's, on the controller's key
    for got in (none, other, emulators):
        assert isinstance(got, Rejected), got
    assert "no source information" in none.reason and "not the controller's publisher" in other.reason
    assert i.admit("controller/event", m.encode(status), (CTL, 7)) == status
    assert sum(i.foreign.values()) == 3 and len(i.report()) == 3


def test_a_process_nobody_claimed_has_no_messages_in_the_run():
    i = Intake(joints=2, task_axes=2)
    ev = m.encode(m.ControllerEvent(rig_time=0.0, level="info", text="drives enabled"))
    assert i.admit("controller/event", ev, (CTL, 0)) is None  # waits for the claim
    assert i.admit("emulator/status", b"{}", (EMU, 0)) is None
    assert i.admit("controller/event", ev, (CTL, 1)) is None
    mine = i.claimed("controller", CTL)  # its own, in order, before anything newer of it
    assert [(w[0], w[2]) for w in mine] == [("controller/event", (CTL, 0)), ("controller/event", (CTL, 1))]
    assert all(isinstance(i.admit(*w), m.ControllerEvent) for w in mine)
    assert isinstance(i.admit("controller/event", ev, (CTL, 2)), m.ControllerEvent)
    waiting = i.settle()
    assert [w[0] for w in waiting] == ["emulator/status"]
    assert isinstance(i.admit(*waiting[0]), Rejected)  # no emulator was claimed


def test_a_copied_source_that_does_not_run_on_stops_the_run():
    i = intake()
    s = Stream(i)
    ev = m.ControllerEvent(rig_time=1.0, level="info", text="x")
    assert s.put("controller/event", ev) == ev
    assert s.put("controller/event", ev) == ev
    with pytest.raises(
        TelemetryMismatchError, match=r"controller/event: .* sequence number 1 where 2 was next"
    ):
        i.admit("controller/event", m.encode(ev), (CTL, 1))  # a forger's copy of the last source


def emulator_status(k: int) -> m.EmulatorStatus:
    return idle_status(rig_time=k * 0.1, k=k, syncs=k)


def test_a_status_lost_in_transit_is_counted_and_named_not_the_end_of_the_run():
    """Zenoh drops what is in flight when a link closes, even under CongestionControl.BLOCK. A
    status is superseded by the next: its loss changes nothing the run reports."""
    i = intake()
    assert i.admit("emulator/status", m.encode(emulator_status(0)), (EMU, 0)) == emulator_status(0)
    assert i.admit("emulator/status", m.encode(emulator_status(3)), (EMU, 3)) == emulator_status(3)
    assert i.admit("emulator/status", m.encode(emulator_status(4)), (EMU, 4)) == emulator_status(4)
    assert i.losses() == ["2 messages of emulator/status lost in transit, each superseded by the next"]
    assert i.report() == []  # lost, not foreign


@pytest.mark.parametrize("sn", [2, 0], ids=["repeated", "gone back"])
def test_a_status_that_repeats_or_goes_back_still_stops_the_run(sn):
    i = intake()
    for k in range(3):
        i.admit("emulator/status", m.encode(emulator_status(k)), (EMU, k))
    with pytest.raises(TelemetryMismatchError, match=rf"emulator/status: .* number {sn} where 3 was next"):
        i.admit("emulator/status", m.encode(emulator_status(9)), (EMU, sn))


def test_an_event_or_a_sample_lost_in_transit_stops_the_run():
    """Every message of the other channels is the run's record: none may be missing."""
    ev = m.ControllerEvent(rig_time=1.0, level="info", text="x")
    i = intake()
    i.admit("controller/event", m.encode(ev), (CTL, 0))
    with pytest.raises(TelemetryMismatchError, match="controller/event: .* number 2 where 1 was next"):
        i.admit("controller/event", m.encode(ev), (CTL, 2))
    i = intake()
    i.admit("controller/sample", m.encode(sample(0, 0)), (CTL, 0))
    with pytest.raises(TelemetryMismatchError, match="controller/sample: .* number 5 where 1 was next"):
        i.admit("controller/sample", m.encode(sample(1, 1)), (CTL, 5))


def test_a_forged_message_with_a_copied_source_does_not_consume_the_real_ones_place_if_rejected():
    i = intake()
    assert isinstance(i.admit("controller/event", b"[1, 2]", (CTL, 0)), Rejected)
    ev = m.ControllerEvent(rig_time=1.0, level="info", text="x")
    assert i.admit("controller/event", m.encode(ev), (CTL, 0)) == ev


# --- cross-checks ----------------------------------------------------------------------------------


def trial(i: Intake, s: Stream, es, iteration=2, attempt=0, seq0=100):
    i.started(iteration, attempt)
    for k, e in enumerate(es):
        assert s.put("controller/sample", sample(seq0 + k, k, e, iteration, attempt)) is not None


def test_a_summary_that_disagrees_with_its_samples_stops_the_run():
    """The issue's forged summary: iteration 2 with max_e 0.0001, put just before the real one."""
    i = intake()
    s = Stream(i)
    trial(i, s, [(0.0081, 0.0354), (0.001, -0.002)])
    forged = summary(samples=2, max_e=(0.0001, 0.0001))
    with pytest.raises(
        TelemetryMismatchError,
        match=r"iteration 2 .* max\|e\| \(0.0001, 0.0001\) against "
        r"\(0.0081, 0.0354\) from its samples",
    ):
        i.check_summary(forged)


def test_a_summary_before_all_its_samples_is_a_mismatch():
    i = intake()
    s = Stream(i)
    trial(i, s, [(0.1, 0.1)])
    with pytest.raises(TelemetryMismatchError, match="it counts 2001 samples, 1 arrived"):
        i.check_summary(summary(samples=2001))


def test_samples_must_run_on():
    i = intake()
    s = Stream(i)
    trial(i, s, [(0.1, 0.1), (0.2, 0.2)])
    with pytest.raises(TelemetryMismatchError, match="seq 103 where 102 was next"):
        s.put("controller/sample", sample(103, 2))
    i = intake()
    s = Stream(i)
    trial(i, s, [(0.1, 0.1)])
    with pytest.raises(TelemetryMismatchError, match="sample k = 5 where k = 1 was next"):
        s.put("controller/sample", sample(101, 5))


def test_samples_of_a_trial_the_run_did_not_start_are_foreign():
    i = intake()
    got = Stream(i).put("controller/sample", sample(1, 0, iteration=9))
    assert isinstance(got, Rejected) and "did not start" in got.reason


def test_a_sample_after_its_summary_is_a_mismatch():
    i = intake()
    s = Stream(i)
    i.started(2, 0)
    i.check_summary(summary(samples=0))
    with pytest.raises(TelemetryMismatchError, match="after its summary"):
        s.put("controller/sample", sample(1, 0))


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)),
        min_size=1,
        max_size=300,
    )
)
def test_recomputed_metrics_equal_the_controllers_kernel_bit_for_bit(rows):
    """Whatever the samples, the intake's reduction and trial_metrics (the numba kernel the
    controller's summary comes from) give the same bits: the comparison can be exact."""
    trace = np.zeros((len(rows), PAPER_LAYOUT.channels))
    for k, (e1, e2, f1, t2) in enumerate(rows):
        trace[k, E1], trace[k, E2], trace[k, F1], trace[k, F2], trace[k, T1], trace[k, T2] = (
            e1,
            e2,
            f1,
            -f1,
            t2 / 3,
            t2,
        )
    met = np.zeros(PAPER_LAYOUT.metrics)
    trial_metrics(trace, len(rows), 2, 2, met)
    check = TrialCheck()
    for k, r in enumerate(trace):
        assert (
            check.add(
                sample(
                    k,
                    k,
                    (float(r[E1]), float(r[E2])),
                    F=(float(r[F1]), float(r[F2])),
                    tau=(float(r[T1]), float(r[T2])),
                )
            )
            is None
        )
    s = summary(samples=len(rows), **metric_fields(PAPER_LAYOUT, met))
    assert check.disagreement(s) is None
    # and one ulp off anywhere is seen
    off = math.nextafter(s.rms_e[1], math.inf)
    assert "rms e" in (check.disagreement(msgspec.structs.replace(s, rms_e=(s.rms_e[0], off))) or "")
