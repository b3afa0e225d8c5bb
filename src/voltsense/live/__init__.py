"""Live operation: talking to real (or emulated) equipment.

Submodules each do one job: :mod:`voltsense.live.c37118` (IEEE C37.118.2-2011 frames),
:mod:`voltsense.live.pmu_server` (a PMU that streams over TCP),
:mod:`voltsense.live.pdc_client` (a concentrator client that reads a PMU stream) and
:mod:`voltsense.live.aligner` (1-s measurement rows from several PMU streams).
"""
