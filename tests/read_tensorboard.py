"""Reads a run's TensorBoard event files back with TensorBoard's own reader (the
EventAccumulator its scalar dashboard uses) and prints {tag: [[step, value], ...]} as JSON.

usage: python3 tests/read_tensorboard.py RUN/tensorboard
"""
import json
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0})
acc.Reload()
print(json.dumps({t: [[e.step, e.value] for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}))
