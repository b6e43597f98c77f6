"""The console scripts, apart from the parts they drive (as ``lerobot/scripts/``).

- ``lift-collect`` (:mod:`~lerobot_lift.scripts.lift_collect`): scripted-expert sim episodes into a LIFT dataset;
- ``lift-convert-vision`` (:mod:`~lerobot_lift.scripts.lift_convert_vision`): any LeRobotDataset to a
  vision-only LIFT one;
- ``lift-train`` (:mod:`~lerobot_lift.scripts.lift_train`): ``lerobot-train`` on D_v + a growing D_f;
- ``lift-dagger`` (:mod:`~lerobot_lift.scripts.lift_dagger`): the online DAgger run (actor + learner);
- ``lift-inspect`` (:mod:`~lerobot_lift.scripts.lift_inspect`): one episode of a force dataset as a PNG (frames,
  wrench, ``has_force`` and ``intervention``).
"""
