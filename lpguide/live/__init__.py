"""Live guidance: the pipeline on frames and poses as they come (``lpguide live``).

- :mod:`lpguide.live.streams`: each source read in its own thread, the newest frame kept (queue
  depth 1), replays and the twin paced on a shared clock, faults seen;
- :mod:`lpguide.live.session`: the session's state machine (sweep, registration, review,
  verification, guidance), the same calls as ``lpguide process``;
- :mod:`lpguide.live.run`: the loop (newest frame, stale ones skipped, latency measured);
- :mod:`lpguide.live.igtl`: OpenIGTLink to 3D Slicer, PLUS's device names;
- :mod:`lpguide.live.web`: the browser view;
- :mod:`lpguide.live.recording`: the session recorded as a dataset that ``lpguide process`` reads;
- :mod:`lpguide.live.app`: all of it put together (:func:`~lpguide.live.app.run_session`).
"""
