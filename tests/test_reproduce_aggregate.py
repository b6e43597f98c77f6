"""examples/reproduce_sim.py --aggregate (lerobot_lift.experiments): pooling training seeds, checked against numbers worked by hand."""

import json
import runpy
import sys
from pathlib import Path

import pytest
from lift_test_utils import run_script_in_process

from lerobot_lift.experiments import reports
from lerobot_lift.experiments.reports import Variant, on_grid
from lerobot_lift.experiments.sim_comparison import aggregate

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "reproduce_sim.py"


def _run(seed: int, lift: list, pi05: list, offline: float) -> dict:
    return {
        "budget": {"online": 400, "evals": 20},
        "seed": seed,
        "curves": {"lift": lift, "pi05_dagger": pi05},
        "markers": {"lift_offline": [400, offline]},
        "generalisation": {},
        "scores": {},
    }


def test_on_grid_averages_repeated_counts_and_interpolates():
    # Two checkpoints at 200 samples (0.4 and 0.6) average to 0.5; 100 lies halfway between 0.0 and 0.5.
    pts = [(0, 0.0), (200, 0.4), (200, 0.6), (400, 1.0)]
    assert on_grid(pts, [0, 100, 200, 300, 400]) == pytest.approx([0.0, 0.25, 0.5, 0.75, 1.0])


def test_aggregate_pools_seeds(tmp_path):
    # Seed 0 is the legacy file without a "seed" field; seed 1 the `_seed1` file.
    seed0 = _run(0, [(0, 0.1), (200, 0.5), (400, 0.7)], [(0, 0.1), (200, 0.2), (400, 0.4)], 0.5)
    del seed0["seed"]
    seed0["scores"] = {
        "lift@0": {"reasons": ["success"] * 5, "steps": [50] * 5},  # the stage-one point: not counted
        "lift@100": {"reasons": ["success", "side_collision"], "steps": [40, 3]},
    }
    (tmp_path / "book_insertion.json").write_text(json.dumps(seed0))
    seed1 = _run(1, [(0, 0.2), (200, 0.3), (400, 0.3)], [(0, 0.2), (200, 0.4), (400, 0.4)], 0.3)
    seed1["scores"] = {"lift@200": {"reasons": ["safety_wrench", "side_collision"], "steps": [20, 9]}}
    (tmp_path / "book_insertion_seed1.json").write_text(json.dumps(seed1))

    aggregate("book_insertion", tmp_path)
    md = (tmp_path / "book_insertion_seeds_summary.md").read_text()
    assert (tmp_path / "book_insertion_seeds_curves.png").stat().st_size > 0
    # LIFT, mean over the online checkpoints (the step-0 point excluded): seed 0 (0.5 + 0.7) / 2 = 0.6,
    # seed 1 0.3; across seeds 0.45 with sample sd |0.6 - 0.3| / sqrt(2) = 0.21.
    assert "| LIFT | 0.45 ± 0.21 | 0.50 ± 0.28 | 0.50 ± 0.28 | seed 0: 0.60, seed 1: 0.30 |" in md
    # pi0.5 DAgger: seeds 0.3 and 0.4; LIFT minus it per seed: +0.30 and -0.10, mean +0.10, ahead once.
    assert "seed 0: 0.30, seed 1: 0.40" in md
    assert "+0.30, -0.10 (mean +0.10; LIFT ahead in 1 of 2)" in md
    # Offline marker: 0.5 and 0.3 -> 0.40 ± 0.14.
    assert "| 0.40 ± 0.14 | seed 0: 0.50, seed 1: 0.30 |" in md
    # Outcomes over both seeds' online checkpoints: 4 rollouts, one success, one safety stop, two side
    # collisions of which one (step 3) is by step 5.
    assert (
        "| variant | rollouts | success | safety_wrench | side_collision | side collisions by step 5 |" in md
    )
    assert "| LIFT | 4 | 25% | 25% | 50% | 25% |" in md


def test_paired_differences_give_a_t_interval_from_three_seeds():
    variants = {"lift": Variant("LIFT", online=True), "pi05_dagger": Variant("pi0.5", online=True)}
    two = {"lift": {0: 0.5, 1: 0.6}, "pi05_dagger": {0: 0.3, 1: 0.5}}
    (line,) = reports.paired_differences(two, variants, "lift", ["pi05_dagger"])
    assert "(mean +0.15; LIFT ahead in 2 of 2)" in line  # two seeds: no interval
    # Differences 0.2, 0.1, 0.3: mean 0.2, sd 0.1, half width 4.303 * 0.1 / sqrt(3) = 0.248.
    three = {"lift": {0: 0.5, 1: 0.6, 2: 0.7}, "pi05_dagger": {0: 0.3, 1: 0.5, 2: 0.4}}
    (line,) = reports.paired_differences(three, variants, "lift", ["pi05_dagger"])
    assert "+0.20, +0.10, +0.30 (mean +0.20, 95% t interval [-0.05, +0.45]; LIFT ahead in 3 of 3)" in line


def test_success_pairs_match_rollouts_by_seed_checkpoint_and_episode():
    variants = {"lift": Variant("LIFT", online=True), "pi05_dagger": Variant("pi0.5", online=True)}
    s, f = "success", "excessive_force"
    runs = {
        0: {
            "scores": {
                "lift@0": {"reasons": [s, s]},
                "pi05_dagger@0": {"reasons": [f, f]},  # stage one
                "lift@200": {"reasons": [s, f, s]},
                "pi05_dagger@200": {"reasons": [f, f, s]},
            }
        },
        1: {
            "scores": {
                "lift@200": {"reasons": [f, s, f]},
                "pi05_dagger@200": {"reasons": [s, f, f]},
                "lift@400": {"reasons": [s]},
            }
        },  # no pi0.5 twin: not paired
    }
    # Seed 0 @200: episode 0 won, episode 2 both; seed 1 @200: episode 0 lost, episode 1 won. 2 won / 1 lost,
    # p = 2 * (1 + 3) / 8 = 1.
    (line,) = reports.success_pairs(runs, variants, "lift", ["pi05_dagger"])
    assert "over 2 checkpoints: 2 won / 1 lost (exact sign test p = 1)" in line
    runs[1]["scores"]["pi05_dagger@400"] = {"reasons": [s, s]}  # another budget's rollout count: skipped
    (line,) = reports.success_pairs(runs, variants, "lift", ["pi05_dagger"])
    assert "over 2 checkpoints: 2 won / 1 lost" in line


def test_t_quantiles_against_published_values():
    # Student t, two-sided 95%: df 1 12.706, df 4 2.776, df 9 2.262, df 19 2.093, df 29 2.045, df 30 2.042.
    quantiles = [round(reports.t95(n), 3) for n in (2, 5, 10, 20, 30, 31)]
    assert quantiles == [12.706, 2.776, 2.262, 2.093, 2.045, 2.042]


def _script(monkeypatch, capsys, *argv: str) -> tuple[int, str, str]:
    """The script in this process (``lift_test_utils.run_script_in_process``), the study not started; it runs
    as a process in tests/test_reproduce_quick.py."""
    from lerobot_lift.experiments import sim_comparison

    return run_script_in_process(monkeypatch, capsys, SCRIPT, argv, [(sim_comparison, "reproduce")])


def test_aggregate_without_results_names_what_is_missing(tmp_path, monkeypatch, capsys):
    code, _, err = _script(monkeypatch, capsys, "--aggregate", f"--results={tmp_path}")
    assert code != 0
    assert "book_insertion_seed*.json" in err


def test_negative_seed_is_refused(tmp_path, monkeypatch, capsys):
    code, _, err = _script(monkeypatch, capsys, "--seed=-1", f"--results={tmp_path}")
    assert code == 2 and "--seed must be >= 0, got -1" in err


def test_score_cache_rolls_out_each_checkpoint_setting_once_and_persists(tmp_path, monkeypatch):
    from lerobot_lift.experiments import steps
    from lerobot_lift.online.evaluate import EvalResult

    calls = []

    def fake_eval(checkpoint, task, env, n_rollouts, overrides, max_steps, seed):
        assert seed == 10_000  # the shared evaluation episodes, the default
        calls.append((str(checkpoint), overrides.get("force_mode"), max_steps))
        return EvalResult(0.5, 0.5, [0.5] * n_rollouts, ["success"] * n_rollouts, [10] * n_rollouts, 1.0)

    monkeypatch.setattr(steps, "evaluate_checkpoint", fake_eval)
    cache = steps.ScoreCache(tmp_path / "scores.json", max_steps=60)
    stage1 = tmp_path / "stage1"
    cache.score("lift@0", stage1, "book_insertion", {"force_mode": "reactive"}, 2)
    cache.score("lift_sop@0", stage1, "book_insertion", {"force_mode": "reactive"}, 2)  # same setting: copied
    cache.score(
        "pi05_dagger@0", stage1, "book_insertion", {"force_mode": "none"}, 2
    )  # another mode: rolled out
    assert calls == [(str(stage1), "reactive", 60), (str(stage1), "none", 60)]
    assert cache.results["lift_sop@0"]["reasons"] == ["success", "success"]
    cache.save()
    again = steps.ScoreCache(tmp_path / "scores.json", max_steps=60)
    again.score("lift_offline@0", stage1, "book_insertion", {"force_mode": "reactive"}, 2)
    assert len(calls) == 2 and set(again.results) == {
        "lift@0",
        "lift_sop@0",
        "pi05_dagger@0",
        "lift_offline@0",
    }


def test_score_cache_survives_a_full_disk_and_names_a_bad_file(tmp_path, monkeypatch):
    import errno
    import pathlib

    from lerobot_lift.experiments import steps

    path = tmp_path / "scores.json"
    cache = steps.ScoreCache(path)
    cache.results = {"lift@0": {"mean_score": 0.5}}
    cache.save()
    good = path.read_text()
    real_write = pathlib.Path.write_text

    def half_then_full(self, text, *args, **kwargs):  # the disk fills mid-write
        real_write(self, text[: len(text) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    cache.results["lift@200"] = {"mean_score": 0.7}
    monkeypatch.setattr(pathlib.Path, "write_text", half_then_full)
    with pytest.raises(OSError, match="No space"):
        cache.save()
    monkeypatch.undo()
    assert path.read_text() == good
    assert [p.name for p in tmp_path.iterdir()] == ["scores.json"]  # no partial left beside it
    assert steps.ScoreCache(path).results == {"lift@0": {"mean_score": 0.5}}

    path.write_text(good[:10])  # cut short from outside
    with pytest.raises(ValueError, match=r"scores\.json is not a score cache"):
        steps.ScoreCache(path)


PLOT_VARIANTS = {
    "pi05_dagger": Variant("pi0.5 w/ online DAgger", online=True),
    "lift_offline": Variant("LIFT w/o online DAgger", online=False),
    "pi05_offline": Variant("pi0.5 w/ offline handheld data", online=False),
    "lift": Variant("LIFT", online=True),
}


def _drawn(ax) -> dict[str, tuple[str, tuple[float, float]]]:
    """label -> (colour, first point) of each labelled line and scatter on ``ax``."""
    from matplotlib.colors import to_hex

    out = {
        line.get_label(): (
            to_hex(line.get_color()),
            tuple(line.get_xydata()[0]) if len(line.get_xydata()) else None,
        )
        for line in ax.get_lines()
    }
    for coll in ax.collections:
        if not coll.get_label().startswith("_"):
            out[coll.get_label()] = (to_hex(coll.get_facecolor()[0]), tuple(coll.get_offsets()[0]))
    return out


def test_each_variant_keeps_its_colour_across_plots_and_offline_points_do_not_hide_each_other():
    fig, (one, pooled) = reports.score_figure(panels=2)
    # One seed's plot without pi05_dagger: LIFT must not take the colour pi05_dagger has elsewhere.
    reports.plot_curves(
        one,
        {"lift": [(0, 0.1), (400, 0.5)]},
        {"lift_offline": (400, 0.4), "pi05_offline": (400, 0.4)},
        PLOT_VARIANTS,
    )
    run = _run(0, [(0, 0.1), (400, 0.5)], [(0, 0.1), (400, 0.3)], 0.4)
    run["markers"]["pi05_offline"] = [400, 0.4]
    reports.pooled_seeds(pooled, {0: run}, PLOT_VARIANTS)
    a, b = _drawn(one), _drawn(pooled)
    assert a["LIFT (dot: a checkpoint)"][0] == b["LIFT (mean of 1)"][0]
    assert a["LIFT (dot: a checkpoint)"][0] != b["pi0.5 w/ online DAgger (mean of 1)"][0]
    for ax_points, label in ((a, "LIFT w/o online DAgger (offline, trained on 400 samples)"), (b, None)):
        offline = {k: v for k, v in ax_points.items() if "offline" in k and "(offline" in k}
        assert len(offline) == 2, offline
        (x1, y1), (x2, y2) = (v[1] for v in offline.values())
        assert y1 == y2 and x1 != x2  # the same score, drawn side by side
        assert label is None or label in ax_points
    assert (
        a["LIFT w/o online DAgger (offline, trained on 400 samples)"][0]
        == b["LIFT w/o online DAgger (offline, 400 samples: mean of 1, small: each seed)"][0]
    )
    assert "thin faint line: one seed" in b
    reports.pyplot().close(fig)


def test_an_online_variant_whose_run_ended_early_finishes_its_learner_alone(tmp_path, monkeypatch):
    """The run ends when the actor has spent its budget; the learner then completes its steps alone."""
    from lerobot_lift.experiments import sim_comparison, steps

    calls = []
    workdir = tmp_path / "runs" / "lift"
    (workdir / "learner" / "checkpoints" / "000600").mkdir(parents=True)
    (workdir / "learner" / "checkpoints" / "last").symlink_to("000600")
    monkeypatch.setattr(steps, "dagger_finished", lambda *a: True)  # the actor has spent its budget
    monkeypatch.setattr(steps, "run_dagger", lambda preset, sets, log, only=None: calls.append(only))
    b = sim_comparison.budget(False)
    configs = Path(__file__).resolve().parents[1] / "configs"
    sim_comparison.run_variant("lift", "book_insertion", tmp_path, b, tmp_path / "s1", tmp_path, 0, configs)
    assert calls == ["learner"]
    (workdir / "learner" / "checkpoints" / "last").unlink()
    (workdir / "learner" / "checkpoints" / f"{b['steps']:06d}").mkdir()
    (workdir / "learner" / "checkpoints" / "last").symlink_to(f"{b['steps']:06d}")
    sim_comparison.run_variant("lift", "book_insertion", tmp_path, b, tmp_path / "s1", tmp_path, 0, configs)
    assert calls == ["learner"]  # at its steps: nothing more to run


def _finished_online_run(base: Path, name: str, b: dict, cache: dict, score: float) -> None:
    """A finished online variant's files as lift-dagger leaves them, and its points in the score cache."""
    workdir = base / "runs" / name
    (workdir / "checkpoints" / "step_000020" / "pretrained_model").mkdir(parents=True)
    (workdir / "learner_trace.jsonl").write_text(
        json.dumps({"step": 20, "online_frames": b["online"]}) + "\n"
    )
    (workdir / "actor").mkdir()
    (workdir / "actor" / "actor_summary.json").write_text(json.dumps({"online_samples": b["online"]}))
    (workdir / "learner" / "checkpoints" / str(b["steps"])).mkdir(parents=True)
    (workdir / "learner" / "checkpoints" / "last").symlink_to(str(b["steps"]))
    for key, value in ((f"{name}@0", 0.1), (f"{name}@20", score)):
        cache[key] = {"mean_score": value, "scores": [value, value], "reasons": ["success", "time_limit"]}


def test_a_run_of_some_presets_keeps_the_seeds_other_finished_variants_in_its_report(tmp_path, monkeypatch):
    from lerobot_lift.experiments import sim_comparison as sc

    b = sc.budget(True)
    base, results = tmp_path / "work", tmp_path / "results"
    cache: dict = {}
    _finished_online_run(base, "pi05_dagger", b, cache, 0.3)  # run by an earlier invocation
    _finished_online_run(base, "lift", b, cache, 0.6)
    (base / "runs" / "lift_sop").mkdir(parents=True)  # started, never finished: not reported
    for key in ("lift@final_id", *(f"lift@final_{f}" for f in sc.SHIFTS["book_insertion"])):
        cache[key] = {"mean_score": 0.5, "scores": [0.5, 0.5], "reasons": ["success", "success"]}
    (base / "scores.json").write_text(json.dumps(cache))
    ran = []
    monkeypatch.setattr(sc.steps, "collect", lambda *a, **k: None)
    monkeypatch.setattr(sc.steps, "frames_of", lambda root: 40)
    monkeypatch.setattr(sc, "stage_one", lambda *a, **k: base / "stage1")
    monkeypatch.setattr(sc, "run_variant", lambda name, *a, **k: ran.append(name))
    monkeypatch.setattr(sc.steps, "evaluate_checkpoint", lambda *a, **k: pytest.fail("nothing is rolled out"))

    sc.reproduce("book_insertion", True, 4, ["lift"], base, results, Path("configs"))
    assert ran == ["lift"]
    saved = json.loads((results / "book_insertion_quick_seed4.json").read_text())
    assert saved["curves"] == {"pi05_dagger": [[0, 0.1], [60, 0.3]], "lift": [[0, 0.1], [60, 0.6]]}
    assert saved["generalisation"]["in-distribution"] == 0.5


class _Result:
    """What ``evaluate_checkpoint`` returns, for a stage one scoring ``scores``."""

    def __init__(self, scores: list[float], reasons: list[str]):
        self.mean_score, self.seconds = sum(scores) / len(scores), 0.0
        self.success_rate = reasons.count("success") / len(reasons)
        self._d = {"mean_score": self.mean_score, "scores": scores, "reasons": reasons}

    def to_dict(self) -> dict:
        return dict(self._d)


def _fresh_work_dir(monkeypatch, sc, base: Path, start: _Result) -> list:
    """A work directory without runs (another machine, a wiped outputs/): every step but scoring mocked."""
    ran = []
    monkeypatch.setattr(sc.steps, "collect", lambda *a, **k: None)
    monkeypatch.setattr(sc.steps, "frames_of", lambda root: 40)
    monkeypatch.setattr(sc, "stage_one", lambda *a, **k: base / "stage1")
    monkeypatch.setattr(sc, "run_variant", lambda name, *a, **k: ran.append(name))
    monkeypatch.setattr(sc.steps, "evaluate_checkpoint", lambda *a, **k: start)
    return ran


def _published_report(results: Path, b: dict, seed: int) -> dict:
    cache: dict = {}
    _finished_online_run(results / "elsewhere", "pi05_dagger", b, cache, 0.3)
    for key in ("lift@0", "lift@20", "lift@final_id"):
        cache[key] = {"mean_score": 0.1, "scores": [0.1, 0.1], "reasons": ["success", "time_limit"]}
    report = {
        "budget": b,
        "seed": seed,
        "curves": {"pi05_dagger": [[0, 0.1], [60, 0.3]], "lift": [[0, 0.1], [60, 0.6]]},
        "markers": {},
        "generalisation": {"in-distribution": 0.5},
        "scores": cache,
    }
    results.mkdir(parents=True, exist_ok=True)
    (results / f"book_insertion_quick_seed{seed}.json").write_text(json.dumps(report))
    return report


def test_a_run_in_a_fresh_work_dir_keeps_the_reports_variants_from_the_same_stage_one(tmp_path, monkeypatch):
    from lerobot_lift.experiments import sim_comparison as sc

    b = sc.budget(True)
    base, results = tmp_path / "work", tmp_path / "results"
    old = _published_report(results, b, 3)
    # This stage one ends every evaluation episode as the report's start points do: the same model.
    ran = _fresh_work_dir(monkeypatch, sc, base, _Result([0.1, 0.1], ["success", "time_limit"]))
    monkeypatch.setattr(
        sc, "_score_variant", lambda name, *a, **k: a[-2].update({name: [(0, 0.1), (60, 0.4)]})
    )
    sc.reproduce("book_insertion", True, 3, ["lift_sop"], base, results, Path("configs"))
    assert ran == ["lift_sop"]
    saved = json.loads((results / "book_insertion_quick_seed3.json").read_text())
    assert saved["curves"] == {**old["curves"], "lift_sop": [[0, 0.1], [60, 0.4]]}
    assert saved["generalisation"] == {"in-distribution": 0.5}  # LIFT's, kept with it
    assert saved["scores"]["pi05_dagger@20"] == old["scores"]["pi05_dagger@20"]
    assert saved["scores"]["lift@final_id"] == old["scores"]["lift@final_id"]
    md = (results / "book_insertion_quick_seed3_summary.md").read_text()
    assert (
        "Kept from the earlier report (trained in another work directory from the same stage one, outside "
        "the wall time below): pi0.5 w/ online DAgger, LIFT." in md
    )


@pytest.mark.parametrize(
    ("start", "differs"),
    [
        (_Result([0.1, 0.5], ["success", "time_limit"]), "scores 1"),  # another score, the same ends
        (_Result([0.1, 0.1], ["time_limit", "time_limit"]), "reasons 1"),  # the same scores, another end
    ],
)
def test_a_reports_variants_from_another_stage_one_are_refused_not_overwritten(
    tmp_path, monkeypatch, start, differs
):
    from lerobot_lift.experiments import sim_comparison as sc

    b = sc.budget(True)
    base, results = tmp_path / "work", tmp_path / "results"
    _published_report(results, b, 3)
    before = (results / "book_insertion_quick_seed3.json").read_text()
    ran = _fresh_work_dir(monkeypatch, sc, base, start)
    monkeypatch.setattr(sc, "_score_variant", lambda name, *a, **k: a[-2].update({name: [(0, 0.1)]}))
    with pytest.raises(
        ValueError,
        match=rf"book_insertion_quick_seed3.json: its pi05_dagger run started from another stage one .*"
        rf"\(rollouts differing: {differs}\); run every preset",
    ):
        sc.reproduce("book_insertion", True, 3, ["lift_sop"], base, results, Path("configs"))
    assert ran == []  # refused right after stage one, before any preset was trained
    assert (results / "book_insertion_quick_seed3.json").read_text() == before
    # The check's rollouts are kept for the next attempt in this directory.
    assert "pi05_dagger@0" in json.loads((base / "scores.json").read_text())


def test_a_kept_variant_keeps_the_reports_points_over_a_stale_cache_and_on_a_second_run(
    tmp_path, monkeypatch
):
    from lerobot_lift.experiments import sim_comparison as sc

    b = sc.budget(True)
    base, results = tmp_path / "work", tmp_path / "results"
    old = _published_report(results, b, 3)
    base.mkdir()
    # A point of pi05_dagger left in this directory's cache with no run behind it: not the report's run.
    stale = {"mean_score": 0.9, "scores": [0.9, 0.9], "reasons": ["success", "success"]}
    (base / "scores.json").write_text(json.dumps({"pi05_dagger@20": stale}))
    _fresh_work_dir(monkeypatch, sc, base, _Result([0.1, 0.1], ["success", "time_limit"]))
    monkeypatch.setattr(
        sc, "_score_variant", lambda name, *a, **k: a[-2].update({name: [(0, 0.1), (60, 0.4)]})
    )
    for _ in range(2):  # the second run reads the merged report as the committed one
        sc.reproduce("book_insertion", True, 3, ["lift_sop"], base, results, Path("configs"))
        saved = json.loads((results / "book_insertion_quick_seed3.json").read_text())
        assert saved["scores"]["pi05_dagger@20"] == old["scores"]["pi05_dagger@20"]
        assert saved["curves"] == {**old["curves"], "lift_sop": [[0, 0.1], [60, 0.4]]}
        assert saved["generalisation"] == {"in-distribution": 0.5}


def test_a_reported_variant_without_a_start_point_is_refused(tmp_path, monkeypatch):
    from lerobot_lift.experiments import sim_comparison as sc

    b = sc.budget(True)
    base, results = tmp_path / "work", tmp_path / "results"
    report = _published_report(results, b, 3)
    del report["scores"]["pi05_dagger@0"]
    (results / "book_insertion_quick_seed3.json").write_text(json.dumps(report))
    _fresh_work_dir(monkeypatch, sc, base, _Result([0.1, 0.1], ["success", "time_limit"]))
    with pytest.raises(ValueError, match=r"pi05_dagger has no scored start point \(pi05_dagger@0\) to check"):
        sc.reproduce("book_insertion", True, 3, ["lift_sop"], base, results, Path("configs"))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("{half", "not a readable report"),
        ({"budget": {"online": 5}}, r"budget \{'online': 5\}, this run has"),
        ({"seed": 2}, "seed 2, this run has 3"),
        ({"curves": {"lift": [[0, "high"]]}}, r"curves\.lift: not a variant's curve"),
        ({"curves": {"no_such_preset": []}}, r"curves\.no_such_preset"),
        ({"markers": {"lift_offline": [60]}}, r"markers\.lift_offline"),
        ({"generalisation": {"grey_book": "good"}}, "generalisation: expected scores by condition"),
        (
            {"scores": {"lift@0": {"mean_score": 0.1, "scores": [0.1]}}},
            r"scores\.lift@0: not a variant's score",
        ),
    ],
)
def test_a_bad_seed_report_is_refused_by_field_before_any_work(tmp_path, change, message):
    from lerobot_lift.experiments import sim_comparison as sc

    b = sc.budget(True)
    path = tmp_path / "r.json"
    good = {"budget": b, "seed": 3, "curves": {}, "markers": {}, "generalisation": {}, "scores": {}}
    path.write_text(change if isinstance(change, str) else json.dumps({**good, **change}))
    with pytest.raises(ValueError, match=message):
        sc.published_seed(path, b, 3)
    path.write_text(json.dumps(good))
    assert sc.published_seed(path, b, 3)["seed"] == 3


def test_an_unreadable_seed_report_is_refused_by_aggregate_naming_it(tmp_path):
    (tmp_path / "book_insertion_seed1.json").write_text("[1, 2")
    with pytest.raises(ValueError, match=r"book_insertion_seed1.json: not a readable report"):
        aggregate("book_insertion", tmp_path)


def test_quick_reports_go_to_a_scratch_directory_not_the_committed_results(monkeypatch, capsys):
    _, out, _ = _script(monkeypatch, capsys, "--quick", "--aggregate")
    scratch = SCRIPT.parents[1] / "outputs" / "quick" / "results"
    assert f"--quick: the reports go to {scratch} (a scratch directory, not results/)" in out
    assert not list((SCRIPT.parents[1] / "results").glob("*quick*"))


# ----- evaluation episodes drawn per seed (--per_seed_episodes) --------------------------------------------
def test_a_work_directory_records_its_evaluation_episodes_and_refuses_the_other_choice(tmp_path):
    from lerobot_lift.experiments import sim_comparison as sc

    sc.claim_evaluation(tmp_path / "own", True)
    assert json.loads((tmp_path / "own" / "settings.json").read_text()) == {"per_seed_episodes": True}
    sc.claim_evaluation(tmp_path / "own", True)  # the same choice resumes
    with pytest.raises(ValueError, match="per_seed_episodes=True, this run asks for per_seed_episodes=False"):
        sc.claim_evaluation(tmp_path / "own", False)
    # A directory scored before the record holds the shared episodes, and is then recorded as such.
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "scores.json").write_text("{}")
    with pytest.raises(ValueError, match="per_seed_episodes=False, this run asks for per_seed_episodes=True"):
        sc.claim_evaluation(tmp_path / "old", True)
    sc.claim_evaluation(tmp_path / "old", False)
    assert json.loads((tmp_path / "old" / "settings.json").read_text()) == {"per_seed_episodes": False}
    (tmp_path / "old" / "settings.json").write_text('{"per_seed_episodes": "no"}')
    with pytest.raises(
        ValueError, match=r"settings\.json: per_seed_episodes: expected true or false, got 'no'"
    ):
        sc.claim_evaluation(tmp_path / "old", False)


def test_a_seed_report_refuses_the_other_choice_of_episodes_and_an_old_one_holds_shared(tmp_path):
    from lerobot_lift.experiments import sim_comparison as sc

    b = sc.budget(True)
    path = tmp_path / "r.json"
    old = {"budget": b, "seed": 3, "curves": {}, "markers": {}, "generalisation": {}, "scores": {}}
    path.write_text(json.dumps(old))  # from before the option: the shared episodes
    assert sc.published_seed(path, b, 3)["seed"] == 3
    with pytest.raises(ValueError, match="per_seed_episodes False, this run has True: move the report aside"):
        sc.published_seed(path, b, 3, per_seed=True)
    path.write_text(json.dumps({**old, "per_seed_episodes": True}))
    assert sc.published_seed(path, b, 3, per_seed=True)["seed"] == 3
    with pytest.raises(ValueError, match="per_seed_episodes True, this run has False"):
        sc.published_seed(path, b, 3)
    path.write_text(json.dumps({**old, "per_seed_episodes": 1}))
    with pytest.raises(ValueError, match="per_seed_episodes: expected true or false, got 1"):
        sc.published_seed(path, b, 3, per_seed=True)


def test_the_pooled_report_says_which_evaluation_episodes_the_seeds_were_scored_on(
    tmp_path, monkeypatch, capsys
):
    for name, per_seed in (("shared", None), ("own", True)):
        for seed in (0, 1):
            run = _run(seed, [(0, 0.1), (400, 0.5)], [(0, 0.1), (400, 0.3)], 0.4)
            if per_seed is not None:
                run["per_seed_episodes"] = per_seed
            (tmp_path / name).mkdir(exist_ok=True)
            (tmp_path / name / f"book_insertion{f'_seed{seed}' if seed else ''}.json").write_text(
                json.dumps(run)
            )
        aggregate("book_insertion", tmp_path / name)
    shared = (tmp_path / "shared" / "book_insertion_seeds_summary.md").read_text()
    assert "Every seed shares the data and the evaluation episodes (20 rollouts per checkpoint)" in shared
    own = (tmp_path / "own" / "book_insertion_seeds_summary.md").read_text()
    assert "each seed is scored on its own evaluation episodes (seed s on those from 10000 + 1000 s" in own
    assert "shares the data and the evaluation episodes" not in own
    assert "+0.20, +0.20 (mean +0.20; LIFT ahead in 2 of 2)" in own  # still paired by seed
    # Seeds scored the two ways do not pool.
    run = json.loads((tmp_path / "own" / "book_insertion_seed1.json").read_text())
    run["per_seed_episodes"] = False
    (tmp_path / "own" / "book_insertion_seed1.json").write_text(json.dumps(run))
    with pytest.raises(
        ValueError, match=r"seeds \[0\] were scored with per_seed_episodes=True .* seeds \[1\] with"
    ):
        aggregate("book_insertion", tmp_path / "own")

    monkeypatch.setattr(sys, "argv", [str(SCRIPT), "--aggregate", f"--results={tmp_path / 'own'}"])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(str(SCRIPT), run_name="__main__")
    assert exit_.value.code == 2 and "pool the seeds of one choice" in capsys.readouterr().err
    monkeypatch.setattr(sys, "argv", [str(SCRIPT), "--aggregate", "--per_seed_episodes"])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(str(SCRIPT), run_name="__main__")
    assert exit_.value.code == 2 and "drop --per_seed_episodes" in capsys.readouterr().err
    # A per-seed run names its own directories: the committed results/ keep the shared-episode seeds.
    monkeypatch.setattr(sys, "argv", [str(SCRIPT), "--seed", "7", "--per_seed_episodes"])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(str(SCRIPT), run_name="__main__")
    assert exit_.value.code == 2 and "give it its own --out and --results" in capsys.readouterr().err


def test_a_seed_run_on_its_own_episodes_scores_every_point_from_them_and_records_it(tmp_path, monkeypatch):
    from lerobot_lift.experiments import sim_comparison as sc
    from lerobot_lift.online.evaluate import EvalResult

    b = sc.budget(True)
    base, results = tmp_path / "work", tmp_path / "results"
    _finished_online_run(base, "pi05_dagger", b, {}, 0.3)  # trained, not yet scored
    seen = []

    def fake_eval(checkpoint, task, env, n_rollouts, overrides, max_steps, seed):
        seen.append(seed)
        return EvalResult(0.5, 0.5, [0.5] * n_rollouts, ["success", "x"], [10] * n_rollouts, 1.0)

    monkeypatch.setattr(sc.steps, "collect", lambda *a, **k: None)
    monkeypatch.setattr(sc.steps, "frames_of", lambda root: 40)
    monkeypatch.setattr(sc, "stage_one", lambda *a, **k: base / "stage1")
    monkeypatch.setattr(sc, "run_variant", lambda name, *a, **k: None)
    monkeypatch.setattr(sc.steps, "evaluate_checkpoint", fake_eval)
    sc.reproduce(
        "book_insertion", True, 3, ["pi05_dagger"], base, results, Path("configs"), per_seed_episodes=True
    )
    assert seen == [13_000, 13_000]  # stage one and the checkpoint, on seed 3's episodes: 10000 + 1000 * 3
    saved = json.loads((results / "book_insertion_quick_seed3.json").read_text())
    assert saved["per_seed_episodes"] is True
    assert json.loads(saved["scores"]["pi05_dagger@20"]["signature"])[-1] == 13_000
    md = (results / "book_insertion_quick_seed3_summary.md").read_text()
    assert "2 evaluation rollouts per checkpoint on this seed's own evaluation episodes (from 13000" in md
    # The same seed on the shared episodes: refused by its report, then (another --results) by its directory.
    with pytest.raises(ValueError, match="per_seed_episodes True, this run has False"):
        sc.reproduce("book_insertion", True, 3, ["pi05_dagger"], base, results, Path("configs"))
    with pytest.raises(ValueError, match="holds runs scored with per_seed_episodes=True, this run asks for"):
        sc.reproduce("book_insertion", True, 3, ["pi05_dagger"], base, tmp_path / "r2", Path("configs"))
    assert seen == [13_000, 13_000]


def test_the_sop_matched_pi05_preset_is_pi05_dagger_with_lift_sops_sampler():
    from lerobot_lift.experiments import sim_comparison as sc

    configs = Path(__file__).resolve().parents[1] / "configs" / "dagger"
    assert {p.stem for p in configs.glob("*.json")} == set(sc.VARIANTS)  # every preset is a variant
    sop, base, lift_sop = (
        json.loads((configs / f"{n}.json").read_text())
        for n in ("pi05_dagger_sop", "pi05_dagger", "lift_sop")
    )
    assert sop["learner"]["sampler"] == lift_sop["learner"]["sampler"] == {"kind": "adaptive"}
    assert (sop["name"], sop["workdir"]) == (
        "pi05_dagger_sop",
        "outputs/sim/book_insertion/runs/pi05_dagger_sop",
    )
    for key in ("name", "workdir"):
        del sop[key], base[key]
    del sop["learner"]["sampler"], base["learner"]["sampler"]
    assert sop == base
    assert sc.VARIANTS["pi05_dagger_sop"].online and list(sc.VARIANTS)[-1] == "pi05_dagger_sop"
    from lerobot_lift.online.config import DAggerConfig

    cfg = DAggerConfig.load(configs / "pi05_dagger_sop.json")  # parses as a run config
    assert (cfg.mode, cfg.learner.sampler.kind, cfg.policy_overrides) == (
        "online",
        "adaptive",
        {"force_mode": "none"},
    )
