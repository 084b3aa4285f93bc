"""Gripper labelling: ranges and CSVs written into the dataset, stats kept, bad input refused, the web API."""

from __future__ import annotations

import json
import socket
import threading
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from lmls.cli import main
from lmls.data import lerobot_format as fmt
from lmls.data import schema
from lmls.data.dataset import EpisodeDataset
from lmls.data.episode import Episode
from lmls.data.inspect import summarize
from lmls.data.label_server import MAX_BODY, TOKEN_HEADER, make_labeller_server
from lmls.data.labels import (
    LABELS_RECORD,
    LabelConfig,
    label_dataset,
    read_labels,
    write_labels,
)
from lmls.data.recordings import read_gripper_csv
from lmls.data.transitions import labelled_frames
from lmls.errors import ConfigError, DatasetError
from lmls.sources.import_common import OutputConfig
from lmls.sources.import_official import ImportOfficialConfig
from lmls.sources.import_official import run as import_official
from test_importers import write_official_demo

from conftest import frame_pattern, make_episode, write_dataset

LENGTHS = (12, 15, 18)


def unlabelled_episodes() -> list[Episode]:
    episodes = [make_episode(length, seed=k) for k, length in enumerate(LENGTHS)]
    for episode in episodes:
        episode.gripper_labels = None
    return episodes


@pytest.fixture
def unlabelled(tmp_path: Path) -> Path:
    return write_dataset(tmp_path / "unlabelled", unlabelled_episodes())


def snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def data_tables(root: Path) -> list:
    return [pq.read_table(p) for p in sorted((root / "data").glob("*/*.parquet"))]


def label(root: Path, **fields: object) -> tuple[list[int], list]:
    return label_dataset(LabelConfig(dataset=root, **fields))  # type: ignore[arg-type]


# --- ranges -------------------------------------------------------------------------------------


def test_closed_ranges_round_trip_and_leave_other_columns_alone(unlabelled: Path) -> None:
    before = data_tables(unlabelled)
    changed, summaries = label(unlabelled, closed=("0:4:9", "1:6"))
    assert changed == [0, 1]
    ds = EpisodeDataset(unlabelled)
    np.testing.assert_array_equal(ds.gripper_labels(0), [0] * 4 + [1] * 5 + [0] * 3)
    np.testing.assert_array_equal(ds.gripper_labels(1), [0] * 6 + [1] * 9)
    np.testing.assert_array_equal(ds.gripper_labels(2), [-1] * 18)  # untouched
    assert [(s.labelled, s.closed, s.closed_ranges) for s in summaries] == [
        (12, 5, [(4, 9)]),
        (15, 9, [(6, 15)]),
        (0, 0, []),
    ]
    after = data_tables(unlabelled)
    for old, new in zip(before, after, strict=True):
        assert new.schema.equals(old.schema, check_metadata=True)
        others = [c for c in old.column_names if c != schema.GRIPPER_KEY]
        assert new.select(others).equals(old.select(others))
    assert summarize(ds).gripper_labelled_fraction == pytest.approx(27 / 45)


def test_episode_flag_open_and_unlabel_edit_only_their_frames(unlabelled: Path) -> None:
    label(unlabelled, episode=2, closed=("5:10",), unlabel=("10:12",))
    label(unlabelled, episode=2, open=("0:3",), unlabel=("16",))
    expected = [0] * 5 + [1] * 5 + [-1] * 2 + [0] * 4 + [-1] * 2
    np.testing.assert_array_equal(read_labels(unlabelled)[2], expected)
    label(unlabelled, open=("1",))  # EP alone: the whole episode
    np.testing.assert_array_equal(read_labels(unlabelled)[1], [0] * 15)


def test_labelled_frames_reach_the_gripper_training_data(unlabelled: Path) -> None:
    label(unlabelled, closed=("0:4:9",), unlabel=("0:0:2",))
    frames, labels = labelled_frames(EpisodeDataset(unlabelled), np.arange(3), None, seed=0)
    np.testing.assert_array_equal(frames, np.arange(2, 12))
    np.testing.assert_array_equal(labels, [0, 0, 1, 1, 1, 1, 1, 0, 0, 0])


def test_stats_equal_those_of_a_dataset_written_with_the_labels(unlabelled: Path, tmp_path: Path) -> None:
    episodes = unlabelled_episodes()
    targets = [(np.arange(n) >= n // 3).astype(np.int64) for n in LENGTHS]
    targets[2][:4] = -1
    for episode, target in zip(episodes, targets, strict=True):
        episode.gripper_labels = target
    reference = write_dataset(tmp_path / "reference", episodes)
    write_labels(unlabelled, dict(enumerate(targets)), "test")
    stats = json.loads((unlabelled / fmt.STATS_PATH).read_text())
    expected = json.loads((reference / fmt.STATS_PATH).read_text())
    assert stats[schema.GRIPPER_KEY].keys() == expected[schema.GRIPPER_KEY].keys()
    for name, value in expected[schema.GRIPPER_KEY].items():
        np.testing.assert_allclose(stats[schema.GRIPPER_KEY][name], value, err_msg=name)
    assert stats[schema.POSE_KEY] == expected[schema.POSE_KEY]
    episodes_file = "meta/episodes/chunk-000/file-000.parquet"
    got, want = pq.read_table(unlabelled / episodes_file), pq.read_table(reference / episodes_file)
    assert got.schema.equals(want.schema)
    for name in (n for n in want.column_names if n.startswith(f"stats/{schema.GRIPPER_KEY}/")):
        np.testing.assert_allclose(np.array(got[name].to_pylist()), np.array(want[name].to_pylist()))


def test_the_record_says_who_labelled_what(unlabelled: Path) -> None:
    label(unlabelled, closed=("1:6:10",), user="ada")
    write_labels(unlabelled, {2: np.zeros(18, np.int64)}, "web", user="bob")
    record = json.loads((unlabelled / "meta" / LABELS_RECORD).read_text())
    assert [(h["user"], h["method"], h["labelled_frames"]) for h in record["history"]] == [
        ("ada", "cli", {"1": 15}),
        ("bob", "web", {"2": 18}),
    ]
    assert record["episodes"]["1"]["closed_ranges"] == [[6, 10]] and record["episodes"]["2"]["user"] == "bob"
    assert record["history"][0]["details"]["config"]["closed"] == ["1:6:10"]


# --- the authors' CSVs --------------------------------------------------------------------------


def demo_folder(parent: Path, name: str, text: str) -> Path:
    folder = parent / name
    folder.mkdir(parents=True)
    (folder / "gripper.csv").write_text(text)
    return folder


def test_authors_csvs_by_folder_name_and_by_episode(unlabelled: Path, tmp_path: Path) -> None:
    demos = tmp_path / "demos"
    demo_folder(demos, "synthetic-0", "close_frame\n5\n")  # episode 0 is named synthetic-0
    demo_folder(demos, "synthetic-2", "close_frame,open_frame\n7,15\n")
    other = demo_folder(tmp_path, "elsewhere", "3\n")
    changed, _ = label(unlabelled, from_csv=(str(demos), f"1:{other / 'gripper.csv'}"))
    assert changed == [0, 1, 2]
    labels = read_labels(unlabelled)
    np.testing.assert_array_equal(labels[0], read_gripper_csv(demos / "synthetic-0", 12))
    np.testing.assert_array_equal(labels[1], read_gripper_csv(other, 15))
    np.testing.assert_array_equal(labels[2], [0] * 7 + [1] * 8 + [0] * 3)


def test_csv_added_after_an_official_import_labels_its_episode(tmp_path: Path) -> None:
    for name, length, close in (("demo_0", 12, 5), ("demo_1", 11, None), ("demo_10", 10, 3)):
        write_official_demo(tmp_path / "src" / name, length, "bgr", close_at=close)
    out = tmp_path / "out"
    import_official(ImportOfficialConfig(source=tmp_path / "src", trust_pickle=True, output=OutputConfig(out=out)))
    (tmp_path / "src" / "demo_1" / "gripper.csv").write_text("close_frame,open_frame\n4,8\n")
    assert label(out, from_csv=(str(tmp_path / "src"),))[0] == [0, 1, 2]
    labels = read_labels(out)
    np.testing.assert_array_equal(labels[1], [0] * 4 + [1] * 4 + [0] * 3)
    np.testing.assert_array_equal(labels[2], [0] * 3 + [1] * 7)  # demo_10 after demo_1, as imported


def test_csv_errors_name_the_file_and_change_nothing(unlabelled: Path, tmp_path: Path) -> None:
    before = snapshot(unlabelled)
    late = demo_folder(tmp_path, "late", "40\n")
    with pytest.raises(DatasetError, match=r"late/gripper\.csv: gripper close frame 40 .*episode 0"):
        label(unlabelled, closed=("1:3",), from_csv=(f"0:{late}",))
    stranger = demo_folder(tmp_path / "x", "stranger", "3\n")
    with pytest.raises(DatasetError, match=r"no episode named 'stranger'.*EP:"):
        label(unlabelled, from_csv=(str(stranger),))
    assert snapshot(unlabelled) == before


# --- refusals -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"closed": ("3:1",)}, r"--closed 3:1: episode 3 does not exist \(episodes 0\.\.2\)"),
        ({"closed": ("1:2", "0:4:13")}, r"frames 4:13 are outside episode 0, which has frames 0\.\.11"),
        ({"episode": 1, "closed": ("2",), "open": ("15",)}, r"--open 15: frames 15:15 are outside episode 1"),
        ({"closed": ("0:4:9",), "unlabel": ("0:8:10",)}, r"--closed 0:4:9 and --unlabel 0:8:10 both label frames 8:9"),
        ({"closed": ("2:1:5", "2:3:9")}, r"both label frames 3:5 of episode 2"),
        ({"episode": 5, "show": True}, r"--episode: episode 5 does not exist"),
    ],
)
def test_bad_ranges_are_refused_and_nothing_changes(unlabelled: Path, fields: dict, message: str) -> None:
    before = snapshot(unlabelled)
    with pytest.raises(DatasetError, match=message):
        label(unlabelled, **fields)
    assert snapshot(unlabelled) == before


def test_write_labels_checks_lengths_values_and_the_dataset(unlabelled: Path, tmp_path: Path) -> None:
    before = snapshot(unlabelled)
    with pytest.raises(DatasetError, match="episode 1 has 15 frames, got 14 labels"):
        write_labels(unlabelled, {0: np.zeros(12, np.int64), 1: np.zeros(14, np.int64)}, "test")
    with pytest.raises(DatasetError, match=r"must be -1, 0 or 1, got \[0 2\]"):
        write_labels(unlabelled, {0: np.r_[np.zeros(11), 2].astype(np.int64)}, "test")
    (unlabelled / "meta" / LABELS_RECORD).write_text("{not json")
    before[f"meta/{LABELS_RECORD}"] = b"{not json"
    with pytest.raises(DatasetError, match=rf"{LABELS_RECORD}: not valid JSON .*delete it"):
        write_labels(unlabelled, {0: np.zeros(12, np.int64)}, "test")
    assert snapshot(unlabelled) == before
    info = json.loads((unlabelled / fmt.INFO_PATH).read_text())
    del info["features"][schema.GRIPPER_KEY]
    (unlabelled / fmt.INFO_PATH).write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"info\.json: not an lmls dataset \(no gripper_label feature\)"):
        read_labels(unlabelled)


def test_a_failure_while_writing_leaves_no_temporary_files(unlabelled: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import lmls.data.labels as labels_module

    before = snapshot(unlabelled)

    def fail(_: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(labels_module, "aggregate_stats", fail)  # after the data files' copies are written
    with pytest.raises(OSError, match="disk full"):
        write_labels(unlabelled, {0: np.ones(12, np.int64)}, "test")
    assert snapshot(unlabelled) == before


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"closed": ("0:4:x",)}, r"--closed '0:4:x': expected EP\[:START\[:STOP\]\]"),
        ({"episode": 0, "closed": ("1:4:9",)}, r"--closed '1:4:9': expected START\[:STOP\]"),
        ({"open": ("0:9:4",)}, "STOP 4 must be greater than START 9"),
        ({"episode": 1, "from_csv": ("0:a.csv",)}, "leave out EP: when --episode is given"),
        ({"port": 70000}, r"port must be in \[0, 65535\], got 70000"),
        ({"display_px": 4}, "display_px must be >= 16"),
    ],
)
def test_config_errors_name_the_field(fields: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        LabelConfig(dataset=Path("ds"), **fields)


# --- the web page -------------------------------------------------------------------------------


@dataclass
class Page:
    """The labelling server under test: its address and the session's token."""

    base: str
    token: str
    port: int

    def fetch(
        self, path: str, payload: object | None = None, token: str | None = "header", **headers: str
    ) -> tuple[int, bytes]:
        """(status, body) of GET `path` (POST with `payload`), the token in the header unless told otherwise
        (None: no token; any other string: that one)."""
        data = None if payload is None else json.dumps(payload).encode()
        sent = {"Content-Type": "application/json", **headers}
        if token is not None:
            sent[TOKEN_HEADER] = self.token if token == "header" else token
        request = urllib.request.Request(self.base + path, data=data, headers=sent)
        try:
            with urllib.request.urlopen(request, timeout=10) as response:
                return response.status, response.read()
        except urllib.error.HTTPError as err:
            return err.code, err.read()


@pytest.fixture
def server(unlabelled: Path) -> Iterator[Page]:
    httpd = make_labeller_server(unlabelled, port=0, display_px=96, start_episode=1, user="web-user")
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    port = httpd.server_address[1]
    token = parse_qs(urlsplit(httpd.url).query)["token"][0]
    assert httpd.url == f"http://127.0.0.1:{port}/?token={token}" and len(token) >= 32
    yield Page(f"http://127.0.0.1:{port}", token, port)
    httpd.shutdown()
    httpd.server_close()


def test_web_api_serves_frames_and_saves_labels(server: Page, unlabelled: Path) -> None:
    status, page = server.fetch(f"/?token={server.token}", token=None)  # the URL the command prints
    assert status == 200 and b"/api/episodes" in page and b"keydown" in page and b"X-Lmls-Token" in page
    episodes = json.loads(server.fetch("/api/episodes")[1])
    assert episodes["start"] == 1 and [e["length"] for e in episodes["episodes"]] == list(LENGTHS)
    status, png = server.fetch(f"/api/frame/1/4.png?token={server.token}", token=None)  # as an <img> asks
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert status == 200 and image.shape == (64, 96, 3)  # 32 x 48 frames scaled up to 96 px
    assert abs(image[..., 0].mean() - frame_pattern(104, 32, 48)[..., 0].mean()) < 3.0
    assert server.fetch("/api/frame/1/4.jpg")[0] == 200
    assert json.loads(server.fetch("/api/labels/1")[1])["labels"] == [-1] * 15
    labels = [0] * 5 + [1] * 7 + [-1] * 3
    own = f"http://127.0.0.1:{server.port}"
    status, body = server.fetch("/api/labels/1", {"labels": labels}, Origin=own)  # what the page itself sends
    assert status == 200 and json.loads(body)["closed_ranges"] == [[5, 12]]
    assert read_labels(unlabelled)[1].tolist() == labels
    assert json.loads(server.fetch("/api/labels/1")[1])["labels"] == labels
    record = json.loads((unlabelled / "meta" / LABELS_RECORD).read_text())
    assert record["history"][-1]["method"] == "web" and record["history"][-1]["user"] == "web-user"


def test_web_api_refuses_bad_requests(server: Page, unlabelled: Path) -> None:
    before = snapshot(unlabelled)
    status, body = server.fetch("/api/labels/1", {"labels": [1] * 14})
    assert status == 400 and "episode 1 has 15 frames, got 14 labels" in json.loads(body)["error"]
    status, body = server.fetch("/api/labels/0", {"labels": "closed"})
    assert status == 400 and "takes" in json.loads(body)["error"]
    status, body = server.fetch("/api/frame/0/12.png")
    assert status == 400 and "frame 12 is outside episode 0" in json.loads(body)["error"]
    status, body = server.fetch("/api/labels/7")
    assert status == 400 and "episode 7 does not exist" in json.loads(body)["error"]
    assert server.fetch("/api/nothing")[0] == 404
    assert snapshot(unlabelled) == before


def _raw(server: Page, request: bytes) -> tuple[int, bytes]:
    """Sends `request` as it is (headers a browser or an attacker writes) and returns (status, body)."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as conn:
        conn.sendall(request)
        answer = b""
        while chunk := conn.recv(65536):
            answer += chunk
    head, _, body = answer.partition(b"\r\n\r\n")
    return int(head.split()[1]), body


def test_web_api_refuses_what_another_page_or_host_sends(server: Page, unlabelled: Path) -> None:
    """A page open in the same browser, a name rebound to 127.0.0.1, a missing or wrong token, path traversal and
    an oversized body are all refused, and the dataset is unchanged."""
    before = snapshot(unlabelled)
    attack = json.dumps({"labels": [1] * 15}).encode()
    host = f"127.0.0.1:{server.port}"
    # a "simple" cross-origin POST (text/plain: no CORS preflight), as evil.example's page can send
    simple = (
        f"POST /api/labels/0 HTTP/1.1\r\nHost: {host}\r\nOrigin: http://evil.example\r\n"
        f"Content-Type: text/plain\r\nContent-Length: {len(attack)}\r\nConnection: close\r\n\r\n"
    ).encode()
    status, body = _raw(server, simple + attack)
    assert status == 403 and "a page from http://evil.example may not write here" in json.loads(body)["error"]
    status, body = _raw(server, simple.replace(b"Origin: http://evil.example\r\n", b"") + attack)
    assert status == 403 and "missing or wrong session token" in json.loads(body)["error"]  # no Origin, no token
    status, body = server.fetch("/api/labels/0", {"labels": [1] * 15}, Origin="http://evil.example")
    assert status == 403 and "may not write here" in json.loads(body)["error"]  # even with the token
    # DNS rebinding: the browser names the attacker's host, which now resolves to 127.0.0.1
    status, body = server.fetch("/api/labels/0", {"labels": [1] * 15}, Host=f"rebound.example:{server.port}")
    assert status == 403 and "is not this server's address" in json.loads(body)["error"]
    assert server.fetch("/api/episodes", Host=f"rebound.example:{server.port}")[0] == 403
    assert server.fetch("/api/episodes", Host="127.0.0.1:1")[0] == 403  # another port is another origin
    for token in (None, "", "x" * 32, server.token[:-1]):  # missing, empty, wrong, almost right
        assert server.fetch("/api/labels/0", {"labels": [1] * 15}, token=token)[0] == 403
        assert server.fetch("/api/episodes", token=token)[0] == 403
    assert server.fetch("/", token=None)[0] == 403  # the page itself needs the printed URL
    assert server.fetch(f"/api/labels/0?token={server.token}", {"labels": [1] * 15}, token=None)[0] == 403
    # path traversal in the frame route, plain and percent-encoded
    for path in ("/api/frame/../../meta/info.json", "/api/frame/0/..%2f..%2fmeta%2finfo.json", "/api/frame/0/1.png/.."):
        assert server.fetch(path)[0] == 404
    # an oversized body is refused before it is read
    huge = (
        f"POST /api/labels/0 HTTP/1.1\r\nHost: {host}\r\n{TOKEN_HEADER}: {server.token}\r\n"
        f"Content-Type: application/json\r\nContent-Length: {MAX_BODY + 1}\r\nConnection: close\r\n\r\n"
    ).encode()
    status, body = _raw(server, huge + b"[")
    assert status == 413 and f"at most {MAX_BODY} bytes" in json.loads(body)["error"]
    assert snapshot(unlabelled) == before
    assert server.fetch("/api/labels/0", {"labels": [1] * 12}, Host=f"localhost:{server.port}")[0] == 200  # ssh -L


def test_web_server_refuses_a_taken_port_and_a_missing_episode(server: Page, unlabelled: Path) -> None:
    with pytest.raises(ConfigError, match=rf"port {server.port}: cannot listen on 127\.0\.0\.1 .*--port"):
        make_labeller_server(unlabelled, port=server.port)
    with pytest.raises(DatasetError, match=r"--episode: episode 3 does not exist"):
        make_labeller_server(unlabelled, start_episode=3)


# --- the command line ---------------------------------------------------------------------------


def test_cli_labels_and_prints_the_summary(unlabelled: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["label", str(unlabelled), "--closed", "0:4:9", "2:10", "--unlabel", "2:0:3"]) == 0
    out = capsys.readouterr().out
    assert "      0      12        12       5  4:9" in out
    assert "      2      18        15       8  10:18" in out
    assert "27/45 frames labelled; 1/3 episodes fully" in out and "wrote the labels of episodes 0, 2" in out
    assert main(["label", str(unlabelled), "--episode", "2", "--show"]) == 0
    out = capsys.readouterr().out
    assert "10:18" in out and "4:9" not in out and "wrote" not in out
    assert main(["label", str(unlabelled), "--closed", "0:4:90"]) == 1
    assert "outside episode 0" in capsys.readouterr().err
