"""Evolution: the steady-state GA (Eq. 14, ``ssga``, pure), the run driver
(``evolution``), its config, checkpoints, run folder, artifacts, memory
check, sharding and multi-host support."""
