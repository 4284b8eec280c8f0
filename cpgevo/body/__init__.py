"""The 3-D robot (beyond the paper's planar evaluation): the MJX environment
(``humanoid``), the one walk backend for MuJoCo C and MJX (``walk3d``), the
3-D fitness and its end-of-run check (``fitness3d``), the ``[physics]``
settings (``physics``), sensory feedback (``feedback``) and videos
(``render``). Never imports the planar walker: what both measure is in
``cpgevo.measure``."""
