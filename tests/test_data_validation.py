"""Test group 6 (validation part): every validate_lift_dataset error, with the key it names.

The bad datasets are written with LeRobot's own API, which accepts what the LIFT recorder refuses.
"""

import numpy as np
import pytest
from lerobot.datasets.dataset_tools import remove_feature
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_lift.data.convert import convert_vision_dataset
from lerobot_lift.data.growing import GrowingLeRobotDataset
from lerobot_lift.data.mixing import LIFTMixedDataset
from lerobot_lift.data.schema import lift_schema
from lerobot_lift.data.synthetic import make_force_dataset, make_vision_dataset
from lerobot_lift.data.validation import LIFTDatasetError, validate_lift_dataset
from lerobot_lift.keys import FORCE_KEYS

CAMS = {"wrist": (8, 8, 3)}


def write(root, features, frames, fps=10):
    ds = LeRobotDataset.create("test/bad", fps=fps, features=features, root=root, use_videos=False)
    for frame in frames:
        ds.add_frame({**frame, "task": "t"})
    ds.save_episode()
    ds.finalize()
    return LeRobotDataset("test/bad", root=root, video_backend="pyav")


def good_frame(wrench=None, has_force=1.0, intervention=1.0, wrench_dim=6):
    return {
        "observation.images.wrist": np.zeros((8, 8, 3), np.uint8),
        "observation.state": np.zeros(4, np.float32),
        "action": np.zeros(3, np.float32),
        "observation.wrench": np.ones(wrench_dim, np.float32)
        if wrench is None
        else np.asarray(wrench, np.float32),
        "has_force": np.array([has_force], np.float32),
        "intervention": np.array([intervention], np.float32),
    }


def test_valid_dataset_passes(tmp_path):
    ds = write(
        tmp_path / "ok",
        lift_schema(CAMS, 4, 3, use_videos=False),
        [good_frame(), good_frame(np.zeros(6), 0.0)],
    )
    validate_lift_dataset(ds)


def test_missing_key(tmp_path):
    features = lift_schema(CAMS, 4, 3, use_videos=False)
    del features["intervention"]
    frame = good_frame()
    del frame["intervention"]
    ds = write(tmp_path / "bad", features, [frame])
    with pytest.raises(LIFTDatasetError, match="missing key 'intervention'"):
        validate_lift_dataset(ds)


def test_wrong_shape(tmp_path):
    features = lift_schema(CAMS, 4, 3, use_videos=False)
    features["observation.wrench"] = {"dtype": "float32", "shape": (3,), "names": None}
    ds = write(tmp_path / "bad", features, [good_frame(wrench_dim=3)])
    with pytest.raises(
        LIFTDatasetError,
        match=r"key 'observation.wrench' has dtype 'float32' and shape \(3,\); expected .* \(6,\)",
    ):
        validate_lift_dataset(ds)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # LeRobot's stats of the NaN column, while writing it
def test_nan_or_inf_wrench_where_force_is_claimed(tmp_path):
    frames = [good_frame(), good_frame([0, np.nan, 0, 0, 0, 0]), good_frame([np.inf, 0, 0, 0, 0, 0])]
    ds = write(tmp_path / "bad", lift_schema(CAMS, 4, 3, use_videos=False), frames)
    with pytest.raises(
        LIFTDatasetError,
        match=r"'observation.wrench' is NaN or Inf in 2 frame\(s\) with 'has_force' = 1 \(first at episode 0, frame 1\)",
    ):
        validate_lift_dataset(ds)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # LeRobot's stats of the NaN column, while writing it
@pytest.mark.parametrize(("key", "value"), [("observation.state", np.nan), ("action", np.inf)])
def test_nonfinite_stats_are_refused_naming_the_key(tmp_path, key, value):
    # LeRobot's writer accepts a NaN state; training would then ship NaN normaliser stats.
    bad = good_frame()
    bad[key] = bad[key].copy()
    bad[key][0] = value
    ds = write(tmp_path / "bad", lift_schema(CAMS, 4, 3, use_videos=False), [good_frame(), bad])
    with pytest.raises(LIFTDatasetError, match=rf"stats of key '{key}' are NaN or Inf \(.*max.*\)"):
        validate_lift_dataset(ds)


def test_nonzero_wrench_where_no_force(tmp_path):
    frames = [
        good_frame(np.zeros(6), 0.0),
        good_frame(np.zeros(6), 0.0),
        good_frame([0, 0, 0.1, 0, 0, 0], 0.0),
    ]
    ds = write(tmp_path / "bad", lift_schema(CAMS, 4, 3, use_videos=False), frames)
    with pytest.raises(
        LIFTDatasetError,
        match=r"'observation.wrench' is not the zero placeholder in 1 frame\(s\) with 'has_force' = 0 \(first at episode 0, frame 2\)",
    ):
        validate_lift_dataset(ds)


def test_flags_must_be_binary(tmp_path):
    ds = write(
        tmp_path / "bad",
        lift_schema(CAMS, 4, 3, use_videos=False),
        [good_frame(has_force=1.0, intervention=0.5)],
    )
    with pytest.raises(LIFTDatasetError, match="'intervention' must be 0 or 1"):
        validate_lift_dataset(ds)


def test_fps_mismatch_between_dv_and_df(tmp_path):
    dv = make_vision_dataset(tmp_path / "dv", (4,), cameras=CAMS, fps=10)
    make_force_dataset(tmp_path / "df", (4,), cameras=CAMS, fps=20)
    df = GrowingLeRobotDataset("synthetic/d_f", tmp_path / "df", video_backend="pyav")
    with pytest.raises(LIFTDatasetError, match="fps mismatch: D_v has fps 10 but D_f has fps 20"):
        validate_lift_dataset(dv, other=df, allow_missing_force_keys=True)
    with pytest.raises(LIFTDatasetError, match="fps mismatch"):
        LIFTMixedDataset(dv, df)


def test_shape_mismatch_and_unfillable_key_between_sources(tmp_path):
    dv = make_vision_dataset(tmp_path / "dv", (4,), cameras={"front": (8, 8, 3)}, state_dim=5)
    make_force_dataset(tmp_path / "df", (4,), cameras=CAMS)
    df = GrowingLeRobotDataset("synthetic/d_f", tmp_path / "df", video_backend="pyav")
    with pytest.raises(LIFTDatasetError) as err:
        validate_lift_dataset(dv, other=df, allow_missing_force_keys=True)
    message = str(err.value)
    assert "key 'observation.state' has shape (5,) in D_v but (4,) in D_f" in message
    assert "key 'observation.images.front' is in D_v but missing from D_f" in message
    assert "key 'observation.images.wrist' is in D_f but missing from D_v" in message


def test_vision_dataset_without_force_keys_is_only_accepted_when_asked(tmp_path):
    dv = make_vision_dataset(tmp_path / "dv", (4,), cameras=CAMS)
    validate_lift_dataset(dv, allow_missing_force_keys=True)
    with pytest.raises(LIFTDatasetError, match=r"missing key 'observation\.wrench'"):
        validate_lift_dataset(dv)


def partial_vision_dataset(root, keep):
    """A D_v written with LeRobot's API that has only ``keep`` of the force keys (values all 1)."""
    features = {
        k: v for k, v in lift_schema(CAMS, 4, 3, use_videos=False).items() if k not in FORCE_KEYS or k == keep
    }
    frame = {k: v for k, v in good_frame().items() if k in features}
    return write(root, features, [frame, frame])


@pytest.mark.parametrize(
    ("keep", "fix"),
    [
        (
            "has_force",
            r"remove 'has_force' \(lerobot-edit-dataset .*\) and add the force keys with `lift-convert-vision`",
        ),
        ("observation.wrench", r"add 'has_force' .* or, .* `lift-convert-vision`"),
    ],
)
def test_mixing_refuses_partial_force_schema_saying_how_to_fix(tmp_path, keep, fix):
    # Filling the other half would give has_force = 1 over a zero wrench, or drop a real wrench's force.
    dv = partial_vision_dataset(tmp_path / "dv", keep)
    make_force_dataset(tmp_path / "df", (4,), cameras=CAMS)
    df = GrowingLeRobotDataset("synthetic/d_f", tmp_path / "df", video_backend="pyav")
    missing = "observation.wrench" if keep == "has_force" else "has_force"
    message = rf"partial force schema: key '{keep}' is present but '{missing}' is missing.*{fix}"
    with pytest.raises(LIFTDatasetError, match=message):
        validate_lift_dataset(dv, allow_missing_force_keys=True)
    with pytest.raises(LIFTDatasetError, match=message):
        LIFTMixedDataset(dv, df)
    with pytest.raises(LIFTDatasetError, match=message):
        LIFTMixedDataset(dv, df, validate=False)


def test_partial_force_schema_fixed_as_advised_mixes(tmp_path):
    dv = partial_vision_dataset(tmp_path / "dv", "has_force")
    removed = remove_feature(dv, ["has_force"], output_dir=tmp_path / "dv_removed", repo_id="test/removed")
    fixed = convert_vision_dataset(removed, tmp_path / "dv_lift")
    make_force_dataset(tmp_path / "df", (4,), cameras=CAMS)
    df = GrowingLeRobotDataset("synthetic/d_f", tmp_path / "df", video_backend="pyav")
    mixed = LIFTMixedDataset(fixed, df)
    assert mixed[0]["has_force"].item() == 0.0 and not mixed[0]["observation.wrench"].any()
