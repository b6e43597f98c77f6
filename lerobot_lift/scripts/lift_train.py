"""``lift-train``: ``lerobot-train`` on D_v + a growing D_f (:mod:`lerobot_lift.online.training`).

Every ``lerobot-train`` option, plus ``--online.repo_id`` / ``--online.root`` (D_f) and ``--sampler.*``
(:class:`~lerobot_lift.data.samplers.MixSamplerConfig`). Without ``--online`` it is ``lerobot-train``::

    lift-train --dataset.repo_id=local/dv --dataset.root=data/dv --online.repo_id=local/df \\
        --online.root=data/df --sampler.kind=adaptive --policy.path=outputs/stage1/pretrained_model
"""
# No `from __future__ import annotations`: LeRobot's `parser.wrap` reads the config type from the annotation.

from lerobot.configs import parser
from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_lift.compat.video import quiet_video_backend
from lerobot_lift.online.training import LIFTTrainPipelineConfig, run
from lerobot_lift.threads import pin_threads


@parser.wrap()
def train(cfg: LIFTTrainPipelineConfig) -> None:
    run(cfg)


def main() -> None:
    pin_threads()  # under torchrun, its OMP_NUM_THREADS (1 per rank unless set)
    quiet_video_backend()
    register_third_party_plugins()
    train()


if __name__ == "__main__":
    main()
