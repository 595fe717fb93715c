"""The QA gate: a clean dataset passes, and each purposely corrupted copy is caught where it was corrupted."""

from __future__ import annotations

import dataclasses
import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from acot.data.qa import QAReport, idle_tail_start, validate_dataset
from acot.data.qa_visual import write_visual_report
from acot.data.spec import ACTION, STATE, ActionSpace, DatasetSpec, FeatureMap, QAThresholds
from tests.data.lerobot_fixtures import (
    DEFAULT_TASKS,
    make_lerobot_dataset,
    rewrite_data,
    rewrite_episodes,
    rewrite_info,
    rewrite_tasks,
    set_value,
    synthetic_episode,
    truncate_video,
)

SPEC = DatasetSpec(name="tiny", fps=20, image_size=(32, 32))
WRIST = "observation.images.wrist"


@pytest.fixture(autouse=True)
def _offline(monkeypatch, tmp_path):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "lerobot_home"))


@pytest.fixture(scope="module")
def clean_root(tmp_path_factory) -> Path:
    """3 episodes x 30 frames, 2 cameras, state, 7-D delta-EEF action with a -1/1 gripper; built once."""
    return make_lerobot_dataset(tmp_path_factory.mktemp("qa") / "clean", SPEC)


@pytest.fixture
def root(clean_root, tmp_path) -> Path:
    """A private copy of the clean dataset to corrupt."""
    return Path(shutil.copytree(clean_root, tmp_path / "copy"))


def only(report: QAReport, check: str):
    """The findings of one check, asserting that no other check fired (each corruption is caught once, precisely)."""
    others = [f.format() for f in report.findings if f.check != check]
    assert not others, f"unexpected findings besides {check}: {others}"
    found = [f for f in report.findings if f.check == check]
    assert found, f"{check} did not fire:\n{report.format_text()}"
    return found


# ---------------------------------------------------------------------------------------------------------------
# Clean data and the report model
# ---------------------------------------------------------------------------------------------------------------


def test_clean_dataset_passes(clean_root):
    report = validate_dataset(clean_root, SPEC, progress=False)
    assert report.ok and report.findings == (), report.format_text()
    assert (report.num_episodes, report.num_frames) == (3, 90)
    assert [e.length for e in report.episodes] == [30, 30, 30]
    assert report.episodes[1].tasks == (DEFAULT_TASKS[1],)
    assert report.episodes[0].video_frames == {"observation.images.front": 30, WRIST: 30}


def test_report_is_json_and_text(root):
    set_value(root, ACTION, episode=1, frame=3, value=float("inf"), dim=0)
    report = validate_dataset(root, SPEC, progress=False)
    data = json.loads(json.dumps(report.to_dict()))
    assert data["ok"] is False and data["num_errors"] == len(report.errors) == 1
    assert data["counts"] == {"finite": {"error": 1, "warning": 0}}
    (finding,) = data["findings"]
    where = tuple(finding[k] for k in ("severity", "check", "episode", "frame", "feature"))
    assert where == ("error", "finite", 1, 3, ACTION) and finding["fix"] and finding["message"]
    lines = report.format_text().splitlines()
    assert lines[0].startswith("QA FAILED") and len(lines) == 2
    assert "episode 1 frame 3 action" in lines[1] and "fix:" in lines[1]


# ---------------------------------------------------------------------------------------------------------------
# One corruption per check
# ---------------------------------------------------------------------------------------------------------------


def test_timestamp_jitter(root):
    set_value(root, "timestamp", episode=0, frame=7, value=7 / 20 + 0.01)
    (finding,) = only(validate_dataset(root, SPEC, progress=False), "fps")
    assert (finding.severity, finding.episode, finding.frame, finding.feature) == ("error", 0, 7, "timestamp")
    assert "fixed rate" in finding.fix


def test_timestamps_not_monotone(root):
    set_value(root, "timestamp", episode=2, frame=10, value=0.2)
    findings = only(validate_dataset(root, SPEC, progress=False), "fps")
    # 0.45 s -> 0.2 s goes back at frame 10; 0.2 s -> 0.55 s then skips ahead at frame 11.
    assert [(f.episode, f.frame, "not increasing" in f.message) for f in findings] == [
        (2, 10, True),
        (2, 11, False),
    ]


def test_wrong_fps_in_info(root):
    rewrite_info(root, lambda info: info | {"fps": 10})
    findings = only(validate_dataset(root, SPEC, progress=False), "fps")
    assert any(f.episode is None and "fps=10" in f.message for f in findings)


def test_camera_with_fewer_frames(root):
    truncate_video(root, WRIST, drop_last=3)
    (finding,) = only(validate_dataset(root, SPEC, progress=False), "sync")
    assert (finding.episode, finding.feature) == (2, WRIST)
    assert "27 frames" in finding.message


def test_missing_video_file(root):
    for path in (root / "videos" / WRIST).glob("*/*.mp4"):
        path.unlink()
    findings = only(validate_dataset(root, SPEC, progress=False), "sync")
    assert [(f.episode, f.feature) for f in findings] == [(0, WRIST), (1, WRIST), (2, WRIST)]
    assert all("unreadable" in f.message for f in findings)


def test_dropped_row(root):
    rewrite_data(root, lambda f: f.drop(index=f.index[(f.episode_index == 1) & (f.frame_index == 12)]))
    report = validate_dataset(root, SPEC, progress=False)
    # The timestamp gap it leaves (0.55 s -> 0.65 s) is reported too: same episode, next frame.
    assert [(f.check, f.episode, f.frame, f.feature) for f in report.findings if f.check != "sync"] == [
        ("fps", 1, 13, "timestamp")
    ]
    sync = {(f.episode, f.frame, f.feature) for f in report.findings if f.check == "sync"}
    assert sync == {
        (1, None, None),
        (1, 12, "frame_index"),
        (1, None, WRIST),
        (1, None, "observation.images.front"),
    }


def test_nan_in_state(root):
    set_value(root, STATE, episode=0, frame=4, value=float("nan"), dim=5)
    (finding,) = only(validate_dataset(root, SPEC, progress=False), "finite")
    assert (finding.episode, finding.frame, finding.feature) == (0, 4, STATE)


def test_inf_in_action_skips_other_action_checks(root):
    set_value(root, ACTION, episode=2, frame=20, value=float("-inf"), dim=6)  # the gripper dimension
    (finding,) = only(validate_dataset(root, SPEC, progress=False), "finite")
    assert (finding.episode, finding.frame, finding.feature) == (2, 20, ACTION)


def test_action_out_of_bounds(root):
    set_value(root, ACTION, episode=1, frame=9, value=1.7, dim=2)
    report = validate_dataset(root, SPEC, progress=False)
    (finding,) = [f for f in report.errors if f.check == "action_bounds"]
    assert (finding.episode, finding.frame, finding.feature) == (1, 9, ACTION)
    assert "dim 2" in finding.message and "[-1, 1]" in finding.message


def test_joint_limits(clean_root, tmp_path):
    joints = ActionSpace(kind="absolute_joint", dim=7, low=(-2.9,) * 7, high=(2.9,) * 7, gripper_index=None)
    spec = dataclasses.replace(SPEC, action_space=joints)
    root = make_lerobot_dataset(tmp_path / "joints", spec, num_episodes=2)
    set_value(root, ACTION, episode=0, frame=0, value=3.1, dim=6)  # with no gripper, dim 6 is a joint
    findings = [f for f in validate_dataset(root, spec, progress=False).errors if f.check == "action_bounds"]
    assert [(f.episode, f.frame) for f in findings] == [(0, 0)] and "joint limits" in findings[0].message


def test_outlier_spike(root):
    # Dimension 0 has the smallest amplitude (0.05): 0.9 is in bounds but ~15 robust std away.
    set_value(root, ACTION, episode=1, frame=12, value=0.9, dim=0)
    (finding,) = only(validate_dataset(root, SPEC, progress=False), "action_outlier")
    assert (finding.episode, finding.frame, finding.feature) == (1, 12, ACTION)
    assert finding.severity == "error"  # 1 of 90 frames > outlier_fraction_error=1%
    lenient = dataclasses.replace(SPEC, qa=QAThresholds(outlier_fraction_error=0.05))
    report = validate_dataset(root, lenient, progress=False)
    assert report.ok and [f.check for f in report.warnings] == ["action_outlier"]


def test_gripper_binary_when_pm1_declared(root):
    def to_binary(frames: pd.DataFrame) -> pd.DataFrame:
        for a in frames[ACTION]:
            a[6] = (a[6] + 1) / 2
        return frames

    rewrite_data(root, to_binary)
    findings = only(validate_dataset(root, SPEC, progress=False), "gripper")
    assert {f.episode for f in findings} == {0, 1, 2} and all(f.frame == 0 for f in findings)
    assert "map gripper to -1/1" in findings[0].fix


def test_gripper_width_over_max(clean_root, tmp_path):
    width = ActionSpace(gripper_encoding="width", gripper_width_max=0.08)
    spec = dataclasses.replace(SPEC, action_space=width)
    root = make_lerobot_dataset(tmp_path / "width", spec, num_episodes=2)
    assert validate_dataset(root, spec, progress=False).ok
    set_value(root, ACTION, episode=1, frame=5, value=80.0, dim=6)  # millimetres in a metre dataset
    (finding,) = only(validate_dataset(root, spec, progress=False), "gripper")
    assert (finding.episode, finding.frame) == (1, 5) and "unit" in finding.fix


def test_long_static_tail_warns_but_passes(root):
    def freeze_tail(frames: pd.DataFrame) -> pd.DataFrame:
        rows = frames.index[frames.episode_index == 0]
        for key in (ACTION, STATE):
            frames.loc[rows[8:], key] = pd.Series(
                [frames.at[rows[7], key].copy() for _ in rows[8:]], rows[8:]
            )
        return frames

    rewrite_data(root, freeze_tail)
    report = validate_dataset(root, SPEC, progress=False)
    (finding,) = only(report, "idle_tail")
    assert report.ok and finding.severity == "warning"
    assert (finding.episode, finding.frame) == (0, 8) and "trim_idle_tail=true" in finding.fix
    assert report.episodes[0].idle_tail == 22


def test_two_texts_for_one_task_index(root):
    rewrite_tasks(root, lambda t: pd.concat([t, pd.DataFrame({"task_index": [0]}, index=["lift the cube"])]))
    findings = only(validate_dataset(root, SPEC, progress=False), "task_text")
    assert any(f.episode is None and "task_index 0 has 2 texts" in f.message for f in findings)
    assert {f.episode for f in findings if f.episode is not None} <= {0, 2}  # the episodes of task 0


def test_paraphrase_pair_warns(root):
    paraphrase = (
        DEFAULT_TASKS[0] + "."
    )  # task 1 renamed to a near copy of task 0, in both tables that name it
    rewrite_tasks(root, lambda t: t.rename(index={DEFAULT_TASKS[1]: paraphrase}))
    rewrite_episodes(
        root,
        lambda e: e.assign(tasks=[[paraphrase] if i == 1 else t for i, t in zip(e.episode_index, e.tasks)]),
    )
    report = validate_dataset(root, SPEC, progress=False)
    (finding,) = only(report, "paraphrase")
    assert report.ok and finding.severity == "warning" and "near-duplicates" in finding.message


def test_too_short_episode(tmp_path):
    episodes = [synthetic_episode(SPEC, 30, seed=0), synthetic_episode(SPEC, 6, seed=1)]
    root = make_lerobot_dataset(tmp_path / "short", SPEC, episodes)
    (finding,) = only(validate_dataset(root, SPEC, progress=False), "length")
    assert finding.episode == 1 and "6 frames" in finding.message


def test_empty_episode(root):
    rewrite_data(root, lambda f: f[f.episode_index != 1])
    (finding,) = only(validate_dataset(root, SPEC, progress=False), "length")
    assert finding.episode == 1 and "empty" in finding.message


def test_missing_camera_and_state(tmp_path):
    front_only = dataclasses.replace(
        SPEC, features=FeatureMap(cameras={"agentview_rgb": "front"}, state_keys=()), use_state=False
    )
    root = make_lerobot_dataset(tmp_path / "front_only", front_only, num_episodes=2)
    assert validate_dataset(root, front_only, progress=False).ok
    findings = only(validate_dataset(root, SPEC, progress=False), "features")
    assert {f.feature for f in findings} == {WRIST, STATE}


def test_declared_environment_state_that_is_missing_warns(clean_root):
    with_env = dataclasses.replace(
        SPEC, features=dataclasses.replace(SPEC.features, env_state_keys=("object",), env_state_dim=4)
    )
    report = validate_dataset(clean_root, with_env, progress=False)
    (finding,) = only(report, "features")
    assert report.ok and finding.severity == "warning" and finding.feature == "observation.environment_state"
    assert "model.conditioning.kind=object_state" in finding.message  # names what cannot train on it


def test_action_dim_mismatch(tmp_path):
    six = dataclasses.replace(
        SPEC, action_space=ActionSpace(dim=6, low=(-1,) * 6, high=(1,) * 6, gripper_index=5)
    )
    root = make_lerobot_dataset(tmp_path / "six", six, num_episodes=2)
    (finding,) = only(validate_dataset(root, SPEC, progress=False), "features")
    assert finding.feature == ACTION and "6 dimensions" in finding.message


def test_not_a_dataset(tmp_path):
    with pytest.raises(ValueError, match="not a LeRobot dataset"):
        validate_dataset(tmp_path, SPEC, progress=False)


# ---------------------------------------------------------------------------------------------------------------
# idle_tail_start (pure numpy, used by the converter to trim)
# ---------------------------------------------------------------------------------------------------------------


def test_idle_tail_start():
    moving = np.linspace(0, 1, 10)[:, None] * np.ones((1, 3))
    held = np.concatenate([moving, np.repeat(moving[-1:], 25, axis=0)])
    assert idle_tail_start(held, None, eps=1e-3, min_frames=20) == 10  # keep [:10], ending on the final pose
    assert idle_tail_start(held, None, eps=1e-3, min_frames=26) is None
    assert idle_tail_start(moving, None, eps=1e-3, min_frames=1) is None
    still = np.zeros((30, 3))
    assert idle_tail_start(still, None, eps=1e-3, min_frames=20) == 1
    # A constant non-zero delta moves the robot: the state shows it is not idle.
    states = np.cumsum(np.full((30, 3), 0.1), axis=0)
    assert idle_tail_start(np.full((30, 3), 0.1), states, eps=1e-3, min_frames=20) is None
    assert idle_tail_start(np.zeros((1, 3)), None, eps=1e-3, min_frames=0) is None


# ---------------------------------------------------------------------------------------------------------------
# Visual report
# ---------------------------------------------------------------------------------------------------------------


def test_visual_report_survives_a_missing_video(root, tmp_path):
    for path in (root / "videos" / WRIST).glob("*/*.mp4"):
        path.unlink()
    curves, cameras = write_visual_report(root, SPEC, tmp_path / "visual", episodes=[1])
    assert _png_size(cameras)[0] > 0 and curves.stat().st_size > 5_000


def _png_size(path: Path) -> tuple[int, int]:
    header = path.read_bytes()[:24]
    assert header[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return struct.unpack(">II", header[16:24])


def test_visual_report(clean_root, tmp_path):
    paths = write_visual_report(clean_root, SPEC, tmp_path / "visual", episodes=[0, 2])
    assert len(paths) == 4 and all(p.parent == tmp_path / "visual" for p in paths)
    for path in paths:
        width, height = _png_size(path)
        assert width >= 200 and height >= 100 and path.stat().st_size > 5_000
    with pytest.raises(ValueError, match="episode 7"):
        write_visual_report(clean_root, SPEC, tmp_path / "visual", episodes=[7])
