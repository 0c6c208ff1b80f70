"""When the plant waits for its joint-state subscribers, and for how long (ROS-free).

The plant's ``/joint_states`` writer keeps one trial of samples (p + 1). After each trial
it waits until every subscriber has acknowledged them; the next trial then overwrites
them. A reader that is alive but behind (a recorder on a loaded machine, a flood filling
its sockets) must lose nothing; a reader that died without a goodbye (SIGKILL: it stays
matched until its DDS lease ends, about 20 s) must not stall the loop for long.

The writer keeps exactly one trial on purpose: Fast DDS adds a heartbeat to every sample
once a writer's history is full, so each reader acknowledges a trial as soon as it has
it. With a deeper history (5 trials, measured) nothing asks the readers until the
periodic heartbeat (3 s), and every trial waited out its full timeout. Left: a volatile
writer drops the samples every reader has acknowledged, so a trial during which the periodic
heartbeat was answered ends with the history not full and waits about 3 s for the next one
(65 times in a 10,000-trial soak).

The rule (:class:`AckGate`): a wait lasts at most ``wait_s`` (the topic contract's
``JOINT_STATES_ACK_WAIT_S``, 5 s: a stall plus Fast DDS's 3 s heartbeat period, after which
a lost acknowledgement is asked for again; the ILC's automatic record timeout allows for it);
after a wait that ran out the reader is taken for gone and the plant does not wait for
``suspend_s`` (10 s); after that, until a wait succeeds again, it waits at
most ``probe_s`` (1 s) and is suspended again if that runs out. A recorder frozen for
2.5 s under a flood lost nothing in the tests (the plant paused 2.7-3.1 s; with a 1 s
wait it lost 140-202 of 4,040 samples); a reader killed outright (it stays matched until its
lease ends, about 20 s) costs one wait of ``wait_s`` and then a probe of ``probe_s`` per
``suspend_s``.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["AckGate"]


@dataclass
class AckGate:
    """The plant's acknowledgement waits: whether to wait, for how long, and what a wait's outcome means."""

    #: the contract's JOINT_STATES_ACK_WAIT_S (the plant passes it)
    wait_s: float
    suspend_s: float = 10.0
    probe_s: float = 1.0
    #: a wait ran out since the last one that succeeded (the next waits are probes)
    doubtful: bool = False
    #: waits that ran out, in all
    missed: int = 0
    #: monotonic time before which the plant does not wait
    suspended_until: float = 0.0

    def timeout(self, now: float) -> float | None:
        """Longest wait after the trial just published (None: suspended, do not wait)."""
        if now < self.suspended_until:
            return None
        return self.probe_s if self.doubtful else self.wait_s

    def outcome(self, acknowledged: bool, now: float) -> None:
        """Record a wait's outcome: answered, the next wait is a full one; ran out, the reader is
        taken for gone: suspended from ``now`` for ``suspend_s``, then probes until one is answered."""
        if acknowledged:
            self.doubtful = False
            return
        self.missed += 1
        self.doubtful = True
        self.suspended_until = now + self.suspend_s
