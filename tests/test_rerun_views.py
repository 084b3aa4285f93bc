"""Rerun views: the .rrd files `lmls inspect --rerun` and `lmls eval --rerun` write, read back with rerun's reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lmls.data.dataset import EpisodeDataset


def read_rrd(path: Path) -> dict[str, dict[str, list]]:
    """entity path -> column name -> values (rows in frame order), through rerun's own RRD reader."""
    from rerun.chunk import RrdReader

    entities: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        columns = entities.setdefault(chunk.entity_path, {})
        order = np.argsort(batch.column("frame").to_numpy()) if "frame" in batch.schema.names else None
        for name in batch.schema.names:
            if name in ("log_time", "rerun.controls.RowId"):
                continue
            values = batch.column(name).to_pylist()
            columns.setdefault(name, []).extend(values if order is None else [values[k] for k in order])
    return entities


def test_inspect_rerun_logs_every_episodes_cameras_images_actions_and_labels(
    dataset_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from lmls.cli import main

    rrd = tmp_path / "data.rrd"
    assert main(["inspect", str(dataset_root), "--out", str(tmp_path / "i.png"), "--rerun", str(rrd)]) == 0
    assert f"wrote {rrd}" in capsys.readouterr().out
    entities = read_rrd(rrd)
    ds = EpisodeDataset(dataset_root)
    assert ds.num_episodes == 3
    for episode in range(ds.num_episodes):
        name, poses = f"episode_{episode:03d}", ds.camera_poses(episode)
        camera = entities[f"/world/{name}/camera"]
        np.testing.assert_allclose(np.array(camera["Transform3D:translation"])[:, 0], poses[:, :3, 3], atol=1e-6)
        rotations = np.array(camera["Transform3D:mat3x3"])[:, 0].reshape(-1, 3, 3)
        np.testing.assert_allclose(rotations.transpose(0, 2, 1), poses[:, :3, :3], atol=1e-6)  # stored by column
        image = entities[f"/world/{name}/camera/image"]
        assert len(image["EncodedImage:blob"]) == len(poses) and len(image["Pinhole:image_from_camera"]) == len(poses)
        labels = np.array(entities[f"/{name}/gripper_closed"]["Scalars:scalars"])[:, 0]
        np.testing.assert_array_equal(labels, ds.gripper_labels(episode))
        arrows = entities[f"/world/{name}/action"]
        np.testing.assert_allclose(
            np.array(arrows["Arrows3D:vectors"])[:, 0], np.diff(poses[:, :3, 3], axis=0), atol=1e-6
        )
        path = np.array(entities[f"/world/{name}/trajectory"]["LineStrips3D:strips"][0][0])
        np.testing.assert_allclose(path, poses[:, :3, 3], atol=1e-6)


def test_the_inspect_png_samples_trajectories_evenly_at_a_hundred_episodes() -> None:
    from lmls.data.inspect import sample_episodes

    assert sample_episodes(100, 12) == [0, 9, 18, 27, 36, 45, 54, 63, 72, 81, 90, 99]
    assert sample_episodes(5, 12) == [0, 1, 2, 3, 4] and sample_episodes(100, 3) == [0, 50, 99]


def test_rerun_without_its_extra_is_refused_in_one_line_before_any_work(
    dataset_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import sys

    from lmls.cli import main

    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    png = tmp_path / "i.png"
    assert main(["inspect", str(dataset_root), "--out", str(png), "--rerun", str(tmp_path / "d.rrd")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--rerun needs rerun-sdk" in err[0] and "lmls[rerun]" in err[0]
    assert not png.exists() and not (tmp_path / "d.rrd").exists()
