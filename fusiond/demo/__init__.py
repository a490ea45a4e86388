"""``fusiond demo`` (and ``make demo``): the whole chain on one machine, on loopback.

simulated controllers  --UDP-->  fusiond run (a real subprocess)  --UDP-->  a subscribing client (this process)

The simulator runs in a thread at real-time pace, in the README's "lab timing"
(:func:`fusiond.sim.config.lab_timing`: stereo 35 ms late, 3 occlusions a
minute), and keeps its ground truth; the client subscribes with ``sub``
(renewing the lease every second), receives the ``pose`` datagrams, and prints
a live line every second: the ingest rate of each stream (from the daemon's
packet counters), the pose rate, latency (``lat``), position and orientation
error against the simulator's truth.  At the end it prints a summary, the
daemon's status document, and writes one figure (``out/demo.png``): the whole
track, a zoom on an occlusion (else the fastest move) with the stereo fixes and
the hold-newest-fix baseline, the position error and the orientation error over
time, each beside holding the newest fix.

Orientation errors are shown after removing the two constant rotations
between the DMP's frame and the truth (its heading reference on the world
side, its mounting misalignment on the body side: no fusion of these sensors
can observe them; see :func:`fusiond.metrics.two_sided_offsets`).

The package, one concept per module: :mod:`.cli` (the command: the daemon as a
subprocess, the session, the live table; :func:`~fusiond.demo.cli.main`),
:mod:`.session` (the loopback actors: the simulator thread that keeps the truth,
the subscribing client), :mod:`.live` (the live table: errors against the truth,
ingest rates, its rows) and :mod:`.summary` (the end of the session: the tracks
beside the truth and the hold-newest-fix baseline, the printed summary, the
figure).
"""
