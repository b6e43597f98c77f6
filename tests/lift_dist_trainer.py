"""``lift-train`` for tests/test_distributed_train.py, run under torchrun: rank 0 commits one more D_f episode
right after loop step ``APPEND_AT`` (an actor's episode arriving mid-training, at a known step instead of a
race), through the project's recorder. Usage: ``torchrun ... tests/lift_dist_trainer.py <append_at> <lift-train
args>``."""

import os
import sys

from lerobot_lift.online import training

APPEND_AT = int(sys.argv[1])
_after_step = training.LIFTTrainingHooks._after_step


def _after_step_then_append(self, train_metrics, batch, output, accelerator):
    _after_step(self, train_metrics, batch, output, accelerator)
    if self.steps + 1 == APPEND_AT and accelerator.process_index == 0:
        from lerobot_lift.data.recorder import ForceEpisodeRecorder
        from lerobot_lift.data.synthetic import record_force_episode

        with ForceEpisodeRecorder.open(self.cfg.online.root) as rec:
            episode = rec.meta.total_episodes
            record_force_episode(
                rec, episode, 20, cameras={"wrist": (16, 16, 3)}, state_dim=8, action_dim=7, seed=5
            )
        print(f"APPENDED episode {episode} after step {APPEND_AT}", flush=True)


training.LIFTTrainingHooks._after_step = _after_step_then_append

if __name__ == "__main__":
    from lerobot_lift.scripts.lift_train import main

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    sys.argv = ["lift-train", *sys.argv[2:]]
    main()
