"""LeRobotDataset v3.0 recording, validation, v2.1 export, replay and re-targeting of recorded XR sessions.

Modules: :mod:`.features` (what a frame holds, XR packing), :mod:`.layout` (paths, metadata,
stats), :mod:`.writer` (the encoding process), :mod:`.recorder` (the ``lerobot`` recorder plugin),
:mod:`.check` (``xrtk dataset info|validate``), :mod:`.export` (v2.1 export), :mod:`.commands`
(CLI), :mod:`.replay_source` (XR source replaying a dataset), :mod:`.bench` (``xrtk bench record``).
Heavy imports (pyarrow, av) happen inside functions so plugin discovery stays cheap.
"""
