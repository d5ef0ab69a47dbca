"""Mechanisms the three tools share, with no opinion about hybrid aircraft.

- :mod:`infra.errors`: the bad-input error (one line naming the file, exit 2); :mod:`infra.cli`: the usage error,
  the one-line parser and the ``--params`` loader every command line uses;
- :mod:`infra.files`: outputs written under a temporary name and renamed, so a failure never leaves a partial file;
- :mod:`infra.provenance`: digests of the code that made an output, so a re-run knows what it can keep;
- :mod:`infra.cluster`: the Dask cluster (local or an existing scheduler) that fleets of logs and sweeps run on;
- :mod:`infra.ekf`: the EKF / RTS steps that identification and the online estimator wrap around ``sitl.model``;
- :mod:`infra.dashboard`: the Rerun recording and blueprint that ``logtools view`` and ``companion run`` show;
- :mod:`infra.dataflash`: the DataFlash byte table that the log reader and the log writer share;
- :mod:`infra.mavlink`: the MAVLink layer of both ends of a link.

Where each sits in the flow, and who may import it: docs/design.md.
"""
