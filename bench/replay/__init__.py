"""Recorded-trace replay: onto a bus with its timing, into the drive, and comparison.

- :mod:`.trace`: a recording or any python-can log as ordered frames with the
  run's metadata.
- :mod:`.bus`: plays frames onto a python-can bus on the trace's schedule and
  measures its own timing.
- :mod:`.drive`: drive-side replay, the recorded master frames into today's
  emulator, in-process and deterministic.
- :mod:`.compare`: the one comparison of frame streams (bit for bit or per
  signal within tolerances) with its first-divergence report.
"""
