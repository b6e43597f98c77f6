"""Every change this plugin makes to LeRobot's own modules, in one place (LeRobot 0.7.x); none at import.

LeRobot has no extension point yet for what these do, so each module here replaces one LeRobot name (or reads
one LeRobot internal), only where LIFT runs, and keeps what it replaces, for everyone else, unchanged:

- :mod:`~lerobot_lift.compat.pi05`: pi0.5's config check and model take the extra model sizes of
  :mod:`~lerobot_lift.compat.variants` (``dummy``, custom), inside :func:`~lerobot_lift.compat.pi05.variant_sizes`
  (LIFT's model is built in it); LeRobot's names are back on leaving it;
- :mod:`~lerobot_lift.compat.processor`: a saved pipeline's parsed config checked before LeRobot builds it,
  while LIFT loads its processors (``checked_configs``); LeRobot's method is back after;
- :mod:`~lerobot_lift.compat.datasets`: per-key frame offsets (the wrench chunk without H images), installed
  when a LIFT config is built; for any other config it resolves exactly as LeRobot's;
- :mod:`~lerobot_lift.compat.serving`: LeRobot's policy server asks a step-serving policy for one refreshed
  action per request, installed when a LIFT policy is built; any other policy is served as before;
- :mod:`~lerobot_lift.compat.train_loop`: the names ``lift-train`` swaps in ``lerobot_train`` for one run,
  and the learner's checkpoint publisher (scoped);
- :mod:`~lerobot_lift.compat.video`: the project's commands pick the video decoder once and drop LeRobot's
  repeated pyav-fallback warning (called by each command);
- :mod:`~lerobot_lift.compat.sim_robot`: what ``lift_dagger`` reads of LeRobot's sim robot and a cycle timer
  that does not pace a sim (read only).

Importing the plugin (LeRobot's discovery does, in every LeRobot command) changes no LeRobot name: a
non-LIFT flow sees LeRobot's originals (``tests/test_compat.py`` checks it in a fresh interpreter, and every
target's signature). What LeRobot would need upstream to drop each is in docs/architecture.md.
"""
