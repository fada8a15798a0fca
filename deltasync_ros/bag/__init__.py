"""Run bags: MCAP files with the ROS 2 profile, written while a run goes and read back alone.

``records`` (named opcodes), ``layout`` (what a bag holds), ``chunks`` (the flush policy),
``writer``, ``reader`` (with salvage) and ``replay`` (summary, stored scenario). The file format
and the topic table are docs/wire-format.md; the CDR codec is ``wire.cdr``.
"""

from deltasync_ros.bag.chunks import ChunkPolicy
from deltasync_ros.bag.layout import Bag, BagLayout, SignalData
from deltasync_ros.bag.reader import read_bag
from deltasync_ros.bag.replay import (
    load_stored_scenario,
    rebuild_summary,
    scenario_text,
    stored_graph,
)
from deltasync_ros.bag.writer import BagWriter

__all__ = ["Bag", "BagLayout", "BagWriter", "ChunkPolicy", "SignalData", "load_stored_scenario",
           "read_bag", "rebuild_summary", "scenario_text", "stored_graph"]
