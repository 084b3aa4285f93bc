"""The labelling page driven as a person would, in headless Chromium (`make test-browser` installs Debian's
chromium and chromium-driver and the `browser` extra): buttons, keys, playback, and the labels on disk."""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from lmls.data.label_server import make_labeller_server
from lmls.data.labels import read_labels

from conftest import make_episode, write_dataset

pytestmark = pytest.mark.browser

webdriver = pytest.importorskip("selenium.webdriver", reason="the browser extra: pip install -e '.[browser]'")
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.common.keys import Keys  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

LENGTHS = (12, 20, 9)
FPS = 4
"""The test dataset's frame rate, not the page's fallback (10), so playback shows that it reads the dataset's."""


def _executable(*names: str) -> str:
    for name in names:
        if found := shutil.which(name):
            return found
    pytest.skip(f"none of {', '.join(names)} is installed: make test-browser installs Debian's chromium and driver")


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    episodes = [make_episode(n, seed=k) for k, n in enumerate(LENGTHS)]
    for episode in episodes:
        episode.gripper_labels = None
    return write_dataset(tmp_path / "unlabelled", episodes, fps=FPS)


@pytest.fixture
def browser(dataset: Path) -> Iterator[tuple[object, str]]:
    httpd = make_labeller_server(dataset, port=0, display_px=96, start_episode=0, user="browser")
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    options = webdriver.ChromeOptions()
    for argument in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=900,900"):
        options.add_argument(argument)
    options.binary_location = _executable("chromium", "chromium-browser", "google-chrome")
    service = webdriver.ChromeService(executable_path=_executable("chromedriver"))
    driver = webdriver.Chrome(service=service, options=options)
    try:
        yield driver, httpd.url
    finally:
        driver.quit()
        httpd.shutdown()
        httpd.server_close()


def _text(driver: object, element: str) -> str:
    return driver.find_element(By.ID, element).text


def _wait_for(driver: object, element: str, text: str, timeout: float = 10.0) -> None:
    WebDriverWait(driver, timeout).until(lambda d: text in _text(d, element), f"#{element} never showed {text!r}")


def _frame(driver: object) -> int:
    return int(_text(driver, "head").split("frame ")[1].split(" ")[0])


def _click(driver: object, button: str, times: int = 1) -> None:
    for _ in range(times):
        driver.find_element(By.ID, button).click()


def test_a_person_labels_with_buttons_and_keys_plays_an_episode_and_saves(
    browser: tuple[object, str], dataset: Path
) -> None:
    driver, url = browser
    driver.get(url)
    _wait_for(driver, "head", "episode 0 (1 of 3")
    _wait_for(driver, "head", "frame 0 of 0..11, unlabelled")
    WebDriverWait(driver, 10).until(lambda d: d.execute_script("return document.getElementById('frame').naturalWidth"))
    assert _text(driver, "status") == "all saved"

    _click(driver, "forward", 3)
    _click(driver, "closed")  # from frame 3 to the end
    _wait_for(driver, "head", "frame 3 of 0..11, closed")
    assert "unsaved: episode 0" in _text(driver, "status")
    _click(driver, "forward", 3)
    _click(driver, "only")
    _click(driver, "open")  # frame 6 alone
    _click(driver, "only")
    _wait_for(driver, "head", "frame 6 of 0..11, open")
    keys = ActionChains(driver)
    keys.send_keys(Keys.ARROW_RIGHT).key_down(Keys.SHIFT).send_keys("u").key_up(Keys.SHIFT).perform()  # frame 7
    _wait_for(driver, "head", "frame 7 of 0..11, unlabelled")
    _click(driver, "forward-10")  # stops at the last frame
    _wait_for(driver, "head", "frame 11 of 0..11, closed")
    _click(driver, "back-10")
    _wait_for(driver, "head", "frame 1 of 0..11, unlabelled")
    _click(driver, "save")
    _wait_for(driver, "status", "all saved")
    expected = [-1, -1, -1, 1, 1, 1, 0, -1, 1, 1, 1, 1]
    np.testing.assert_array_equal(read_labels(dataset)[0], expected)

    _click(driver, "next-episode")
    _wait_for(driver, "head", "episode 1 (2 of 3")
    assert driver.execute_script("return fps") == FPS
    _click(driver, "play")
    start = time.monotonic()
    WebDriverWait(driver, 10, poll_frequency=0.05).until(lambda d: _frame(d) >= 4, "playback never advanced")
    assert 3 / FPS < time.monotonic() - start < 3 * 4 / FPS  # four frames at the dataset's rate
    _click(driver, "play")  # pause
    paused = _frame(driver)
    time.sleep(3 / FPS)
    assert _frame(driver) == paused and "play" in _text(driver, "play")
    ActionChains(driver).send_keys(" ").perform()  # space plays on to the episode's end, where playback stops
    _wait_for(driver, "head", "frame 19 of 0..19", timeout=20)
    WebDriverWait(driver, 5).until(lambda d: "pause" not in _text(d, "play"), "playback went on past the end")
    _click(driver, "back-10")  # frame 9: the ticked box makes the key mark this frame only
    _click(driver, "only")
    ActionChains(driver).send_keys("o").perform()
    _click(driver, "only")
    _wait_for(driver, "head", "frame 9 of 0..19, open")
    _click(driver, "forward-10")
    keys = ActionChains(driver)
    keys.send_keys("c").send_keys("p").perform()  # frame 19 closed, then back to episode 0 (labels kept in memory)
    _wait_for(driver, "head", "episode 0 (1 of 3")
    assert "unsaved: episode 1" in _text(driver, "status")
    ActionChains(driver).send_keys("s").perform()
    _wait_for(driver, "status", "all saved")
    labels = read_labels(dataset)
    np.testing.assert_array_equal(labels[0], expected)
    np.testing.assert_array_equal(labels[1], [-1] * 9 + [0] + [-1] * 9 + [1])
    np.testing.assert_array_equal(labels[2], [-1] * LENGTHS[2])  # never opened, never written
