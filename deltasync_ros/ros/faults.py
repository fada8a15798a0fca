"""Test-only fault injection of the agent nodes (parameter ``fault``: KIND@STEP).

Kept out of the production loop: the host asks ``copies_to_publish`` how many copies of its
step-k sample to send, and that is the only place a fault acts.
"""

from __future__ import annotations

import os
import time

from deltasync_ros.ros.params import ParameterError

FAULT_KINDS = ("crash", "hang", "drop", "duplicate", "nostart", "mute", "rejoin")


def parse_fault(text: str, where: str = "fault"):
    """'' -> None; 'KIND@STEP' -> (kind, step)."""
    if not text:
        return None
    kind, _, step = text.partition("@")
    if kind not in FAULT_KINDS or not step.isdigit():
        raise ParameterError(f"{where}: fault: expected KIND@STEP with KIND in "
                             f"{', '.join(FAULT_KINDS)}, found {text!r}")
    if kind in ("nostart", "mute", "rejoin") and int(step) != 0:  # they act before the start
        raise ParameterError(f"{where}: fault: {kind} acts before the start: expected "
                             f"{kind}@0, found {text!r}")
    return kind, int(step)


def stay_mute(interrupted) -> None:
    """"mute@0": the process is up with its endpoints open but never says hello nor reports
    (a process stuck in its start-up), until ``interrupted()``; the supervisor's start-up
    stall rule catches it."""
    while not interrupted():
        time.sleep(0.1)


# "rejoin@0": once every input has said hello and its writers have had REJOIN_FAULT_AFTER_S to
# say hello to the readers they matched (so that its peers are ready on the old participant's
# writers), the process rejoins once, with a pause of REJOIN_FAULT_PAUSE_S between the old
# participant and the new (so that its peers see the old one leave first): the rejoin of a
# starved start-up, on demand
REJOIN_FAULT_AFTER_S = 2.0
REJOIN_FAULT_WAIT_MAX_S = 10.0  # for writers without a matched reader (no out-neighbour)
REJOIN_FAULT_PAUSE_S = 3.0


def copies_to_publish(fault, k: int) -> int:
    """How many copies of this agent's step-k sample to publish (1 without a fault at step k);
    "crash" exits the process (code 3), "hang" never returns (alive and silent)."""
    if fault is None or fault[1] != k or fault[0] in ("nostart", "mute", "rejoin"):
        return 1  # those act before the start
    kind = fault[0]
    if kind == "crash":
        os._exit(3)
    if kind == "hang":
        while True:  # the supervisor's progress timeout catches it
            time.sleep(1.0)
    return {"drop": 0, "duplicate": 2}[kind]
