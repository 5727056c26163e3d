"""Twin mode: the simulation beside the hardware.

- ``mirror``: the twin's world following measured joint states, predicting every taxel;
- ``observer``: pulling the twin's object towards where the hand says the real one is;
- ``session``: the session files (written tick by tick, read back);
- ``compare``: the gap between the real and the predicted traces;
- ``calibrate``: the strip's (and the contact's) parameters fitted to sessions, checked;
- ``object_check``: which object the real traces fit;
- ``trace_metrics``: the one definition of NRMSE, loaded taxels and rest;
- ``live``: the loop that reads the hardware (real/) and feeds the mirror, the only module here
  that imports the hardware layer.

Layering: twinmode uses twin (the simulation) and learn (Table II features); only
``twinmode.live`` uses real; nothing below (twin, real, augment, learn) imports twinmode.
"""
