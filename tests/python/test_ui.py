"""The web page (`GET /`) and the API docs (`GET /docs`) in a real browser: Debian's chromium
driven by chromedriver through Selenium, against the real sea-serve binary. Expectations come
from the API's own answers for the same image. SEA_UI_SCREENSHOTS=1 writes the screenshots
shown in docs/ui.md into docs/ui/."""

import base64
import json
import os
import struct
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
from PIL import Image
from conftest import REPO, TIMEOUT, Server, metric, status, wait_for
from selenium import webdriver
from selenium.common.exceptions import TimeoutException
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.support.ui import Select, WebDriverWait

GOLDEN = REPO / "models" / "sea-tiny" / "golden" / "case0.jpg"
WAIT = 30


@pytest.fixture(scope="module")
def browser():
    opts = webdriver.ChromeOptions()
    opts.binary_location = "/usr/bin/chromium"
    # A fake camera (Chromium's test pattern) that needs no permission prompt.
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1280,1000",
              "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"performance": "ALL"})
    driver = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)
    yield driver
    driver.quit()


@pytest.fixture(scope="module")
def server(sea_server):
    return f"http://{sea_server.http}"


def api(base: str, image: bytes, **params) -> dict:
    q = urllib.parse.urlencode({"heatmap": "raw", "heatmaps": "all", **params})
    req = urllib.request.Request(f"{base}/v1/affordance?{q}", data=image, headers={"Content-Type": "image/jpeg"})
    return json.load(urllib.request.urlopen(req, timeout=TIMEOUT))


def floats(heatmap: dict) -> list[float]:
    raw = base64.b64decode(heatmap["data"])
    return list(struct.unpack(f"<{len(raw) // 4}f", raw))


def predicts(base: str) -> float:
    return metric(urllib.parse.urlsplit(base).netloc, 'sea_requests_total{route="/v1/affordance",status="200"}')


def open_page(driver, base: str) -> None:
    driver.get(f"{base}/")
    WebDriverWait(driver, WAIT).until(lambda d: d.find_element(By.ID, "model-name").text.startswith("sea-tiny"))


def upload(driver, path: Path) -> None:
    driver.find_element(By.ID, "file").send_keys(str(path))


def captions(driver) -> list[str]:
    # Read in one script: the list is rebuilt when an answer arrives.
    return driver.execute_script(
        "return [...document.querySelectorAll('#captions .caption-text')].map((e) => e.textContent);")


def wait_captions(driver, want: list[str]) -> None:
    try:
        WebDriverWait(driver, WAIT).until(lambda d: captions(d) == want)
    except TimeoutException:
        pytest.fail(f"captions {captions(driver)} != {want}; error: {driver.find_element(By.ID, 'error').text}")


def alpha_at(driver, x: int, y: int) -> int:
    return driver.execute_script(
        "return document.getElementById('overlay').getContext('2d').getImageData(arguments[0], arguments[1], 1, 1).data[3];", x, y)


def boxes(driver, *ids: str) -> list[list[float]]:
    """The page boxes (left, top, width, height) of these elements."""
    return driver.execute_script(
        "return arguments[0].map((id) => { const r = document.getElementById(id).getBoundingClientRect();"
        " return [r.left, r.top, r.width, r.height]; });", list(ids))


def error_text(driver) -> str:
    WebDriverWait(driver, WAIT).until(lambda d: d.find_element(By.ID, "error").is_displayed())
    return driver.find_element(By.ID, "error").text


def zero_far_from(values: list[float], w: int, h: int, margin: int) -> tuple[int, int]:
    """A pixel where the map is 0 and stays 0 for `margin` pixels around (so no edge of a
    drawn region can reach it). Not outside the map's bounding box: a weakly supervised
    map's regions are scattered, and their box is often the whole image."""
    # Summed-area table of the non-zero pixels.
    sat = [[0] * (w + 1) for _ in range(h + 1)]
    for y in range(h):
        row, above, here = values[y * w:(y + 1) * w], sat[y], sat[y + 1]
        run = 0
        for x in range(w):
            run += row[x] != 0
            here[x + 1] = above[x + 1] + run
    for y in range(margin, h - margin, 3):
        for x in range(margin, w - margin, 3):
            y0, y1, x0, x1 = y - margin, y + margin + 1, x - margin, x + margin + 1
            if sat[y1][x1] - sat[y0][x1] - sat[y1][x0] + sat[y0][x0] == 0:
                return x, y
    pytest.fail(f"the map has no zero pixel {margin} pixels from its regions")


def test_upload_draws_the_apis_answer_and_beta_redraws_without_a_request(browser, server):
    image = GOLDEN.read_bytes()
    want = api(server, image)
    open_page(browser, server)
    upload(browser, GOLDEN)
    wait_captions(browser, [p["caption"] for p in want["predictions"]])
    assert "synthetic" in browser.find_element(By.ID, "model-description").text.lower()
    assert "inference" in browser.find_element(By.ID, "timing").text

    top = want["predictions"][0]["heatmap"]
    w, h = top["width"], top["height"]
    assert (w, h) == (want["image"]["width"], want["image"]["height"])
    assert alpha_at(browser, top["peak"]["x"], top["peak"]["y"]) > 0
    x, y = zero_far_from(floats(top), w, h, 12)
    assert alpha_at(browser, x, y) == 0
    # The map lies on the picture: both canvases cover the same box on the page, and the
    # hidden camera view takes no room.
    picture, overlay, video = boxes(browser, "picture", "overlay", "video")
    assert picture == overlay, (picture, overlay)
    assert picture[2] > 0 and abs(picture[3] / picture[2] - h / w) < 0.01, picture
    assert video[2:] == [0, 0], video

    # The second caption's own map.
    second = want["predictions"][1]
    browser.find_elements(By.CSS_SELECTOR, "#captions button")[1].click()
    WebDriverWait(browser, WAIT).until(lambda d: d.find_element(By.ID, "selected").text.startswith(second["caption"]))
    hm = second["heatmap"]
    assert alpha_at(browser, hm["peak"]["x"], hm["peak"]["y"]) > 0
    browser.find_elements(By.CSS_SELECTOR, "#captions button")[0].click()

    # β from the keyboard: the coverage changes, no request is sent.
    before = predicts(server)
    coverage = browser.find_element(By.ID, "overlay").get_attribute("data-coverage")
    slider = browser.find_element(By.ID, "beta")
    for _ in range(25):
        slider.send_keys(Keys.ARROW_RIGHT)
    WebDriverWait(browser, WAIT).until(
        lambda d: d.find_element(By.ID, "overlay").get_attribute("data-coverage") != coverage)
    assert float(browser.find_element(By.ID, "overlay").get_attribute("data-coverage")) < float(coverage)
    assert predicts(server) == before

    if os.environ.get("SEA_UI_SCREENSHOTS"):
        # The screenshots show the bundle's first example image, as a newcomer sees it.
        listing = json.loads(get(server, "/v1/models/sea-tiny/samples"))["samples"]
        want = api(server, get(server, listing[0]["url"]))
        WebDriverWait(browser, WAIT).until(lambda d: len(sample_buttons(d)) == len(listing))
        sample_buttons(browser)[0].click()
        wait_captions(browser, [p["caption"] for p in want["predictions"]])
        out = REPO / "docs" / "ui"
        out.mkdir(exist_ok=True)
        browser.set_window_size(1280, 1150)
        browser.execute_script(
            "const b = document.getElementById('beta'); b.value = 0.5; b.dispatchEvent(new Event('input'));"
            "document.activeElement.blur(); window.scrollTo(0, 0);")
        time.sleep(0.5)
        browser.save_screenshot(str(out / "desktop.png"))
        browser.set_window_size(390, 1500)
        time.sleep(0.5)
        browser.save_screenshot(str(out / "phone.png"))
        browser.set_window_size(1280, 1000)


def get(base: str, path: str) -> bytes:
    return urllib.request.urlopen(f"{base}{path}", timeout=TIMEOUT).read()


def sample_buttons(driver) -> list:
    return driver.find_elements(By.CSS_SELECTOR, "#samples button")


def test_an_example_image_runs_the_prediction_of_its_file(browser, server):
    listing = json.loads(get(server, "/v1/models/sea-tiny/samples"))["samples"]
    assert len(listing) >= 2
    open_page(browser, server)
    # One button per example, labelled, enabled once its picture has arrived.
    WebDriverWait(browser, WAIT).until(lambda d: len(sample_buttons(d)) == len(listing)
                                       and all(b.is_enabled() for b in sample_buttons(d)))
    buttons = sample_buttons(browser)
    assert [b.text for b in buttons] == [s["label"] for s in listing]
    assert all(browser.execute_script("return arguments[0].querySelector('img').naturalWidth", b) > 0 for b in buttons)
    # Beside "choose a file", before the drop hint and the camera.
    file_box, samples_box, camera = boxes(browser, "file", "samples-box", "camera-start")
    assert file_box[1] < samples_box[1] < camera[1], (file_box, samples_box, camera)

    for i, how in ((0, "click"), (1, "keyboard")):
        want = api(server, get(server, listing[i]["url"]))
        if how == "click":
            buttons[i].click()
        else:  # Tab-reachable, Enter runs it
            browser.execute_script("arguments[0].focus();", buttons[i])
            browser.switch_to.active_element.send_keys(Keys.ENTER)
        wait_captions(browser, [p["caption"] for p in want["predictions"]])
        assert [b.get_attribute("aria-pressed") for b in sample_buttons(browser)] == [
            str(k == i).lower() for k in range(len(listing))]
        top = want["predictions"][0]["heatmap"]
        w, h = top["width"], top["height"]
        assert (w, h) == (listing[i]["width"], listing[i]["height"])
        WebDriverWait(browser, WAIT).until(lambda d: d.execute_script(
            "const c = document.getElementById('overlay'); return [c.width, c.height];") == [w, h])
        assert alpha_at(browser, top["peak"]["x"], top["peak"]["y"]) > 0
        x, y = zero_far_from(floats(top), w, h, 12)
        assert alpha_at(browser, x, y) == 0

    # Choosing a file instead: no example is marked.
    upload(browser, GOLDEN)
    wait_captions(browser, [p["caption"] for p in api(server, GOLDEN.read_bytes())["predictions"]])
    assert all(b.get_attribute("aria-pressed") == "false" for b in sample_buttons(browser))

    # Phone width: every thumbnail within the screen, none overlapping another.
    browser.set_window_size(390, 1000)
    try:
        WebDriverWait(browser, WAIT).until(lambda d: d.execute_script("return window.innerWidth") < 500)
        width = browser.execute_script("return document.documentElement.clientWidth")
        rects = browser.execute_script(
            "return [...document.querySelectorAll('#samples button')].map((b) => { const r = b.getBoundingClientRect();"
            " return [r.left, r.top, r.right, r.bottom]; });")
        assert all(0 <= r[0] and r[2] <= width and r[2] - r[0] >= 44 for r in rects), (width, rects)
        for a, b in zip(rects, rects[1:]):
            assert a[2] <= b[0] or a[3] <= b[1] or b[3] <= a[1], (a, b)
    finally:
        browser.set_window_size(1280, 1000)


def test_an_intent_query_filters_the_list(browser, server):
    image = GOLDEN.read_bytes()
    want = api(server, image, action="hold", text="I will hold the bottle", top_k=5)
    open_page(browser, server)
    upload(browser, GOLDEN)
    WebDriverWait(browser, WAIT).until(lambda d: len(captions(d)) == 5)
    Select(browser.find_element(By.ID, "action")).select_by_value("hold")
    browser.find_element(By.ID, "text").send_keys("I will hold the bottle")
    browser.find_element(By.ID, "ask").click()
    expected = ["“I will hold the bottle”"] + [p["caption"] for p in want["predictions"]]
    wait_captions(browser, expected)
    assert all(c.startswith("I will hold") for c in expected[1:])
    nearest = browser.find_elements(By.CSS_SELECTOR, "#nearest li")
    assert nearest[0].text.startswith(want["query"]["nearest"][0]["caption"])


def test_the_camera_captures_and_goes_live_one_frame_at_a_time(browser, server):
    open_page(browser, server)
    browser.find_element(By.ID, "camera-start").click()
    WebDriverWait(browser, WAIT).until(lambda d: d.find_element(By.ID, "camera-capture").is_enabled())
    WebDriverWait(browser, WAIT).until(lambda d: d.execute_script("return document.getElementById('video').videoWidth") > 0)
    browser.find_element(By.ID, "camera-capture").click()
    WebDriverWait(browser, WAIT).until(lambda d: len(captions(d)) == 5)
    # The fake camera's frame size is the answer's image size.
    size = browser.execute_script("const v = document.getElementById('video'); return [v.videoWidth, v.videoHeight];")
    canvas = browser.execute_script("const c = document.getElementById('overlay'); return [c.width, c.height];")
    assert canvas == size
    # The answer is drawn on the captured frame, below the camera view, not over the view.
    picture, overlay, video = boxes(browser, "picture", "overlay", "video")
    assert picture == overlay and video[3] > 0 and overlay[1] >= video[1] + video[3], (picture, overlay, video)
    # Live: frames keep following answers, one at a time (the page counts the most it ever
    # had in flight).
    before = predicts(server)
    browser.find_element(By.ID, "camera-live").click()
    wait_for(lambda: predicts(server) - before >= 3, "three live frames answered")
    browser.find_element(By.ID, "camera-live").click()
    assert browser.execute_script("return window.seaMaxInFlight") == 1


def test_bad_files_and_a_busy_server_get_plain_words(browser, server, sea_serve_binary, tmp_path):
    open_page(browser, server)
    text = tmp_path / "notes.txt"
    text.write_text("not an image at all")
    upload(browser, text)
    assert "not an image" in error_text(browser)

    big = tmp_path / "big.jpg"
    big.write_bytes(GOLDEN.read_bytes() + os.urandom(20 * 1024 * 1024))
    browser.execute_script("document.getElementById('error').hidden = true;")
    upload(browser, big)
    assert "too large" in error_text(browser)

    # A burst of large images keeps a queue of one full: the page's image is turned away.
    busy_server = Server(sea_serve_binary, "--max-queue-size", "1", "--max-batch-size", "1")
    busy = f"http://{busy_server.http}"
    burst_image = tmp_path / "burst.jpg"
    Image.effect_noise((3000, 2000), 64).convert("RGB").save(burst_image, quality=95)
    burst = burst_image.read_bytes()
    stop = threading.Event()

    def load():
        while not stop.is_set():
            try:
                api(busy, burst, heatmap="none")
            except urllib.error.HTTPError:
                pass

    threads = [threading.Thread(target=load) for _ in range(6)]
    try:
        open_page(browser, busy)
        for t in threads:
            t.start()
        wait_for(lambda: metric(busy_server.http, 'sea_rejected_total{reason="overloaded"}') > 0, "the burst filling the queue")
        for _ in range(10):  # the page's request may slip between two of the burst's
            browser.execute_script("document.getElementById('error').hidden = true;")
            upload(browser, GOLDEN)
            browser.execute_script("document.getElementById('file').value = '';")
            try:
                if "busy" in error_text(browser):
                    break
            except TimeoutException:
                continue
        else:
            pytest.fail("the page never reported the server busy")
        assert "Try again in 1 s" in browser.find_element(By.ID, "error").text
    finally:
        stop.set()
        for t in threads:
            t.join()
        busy_server.stop()


def test_no_request_leaves_the_origin(browser, server):
    browser.get_log("performance")  # drop what earlier tests logged
    open_page(browser, server)
    upload(browser, GOLDEN)
    WebDriverWait(browser, WAIT).until(lambda d: len(captions(d)) == 5)
    browser.get(f"{server}/docs/")
    WebDriverWait(browser, WAIT).until(lambda d: "/v1/affordance" in d.find_element(By.TAG_NAME, "body").text)
    origin = urllib.parse.urlsplit(server).netloc
    urls = []
    for entry in browser.get_log("performance"):
        msg = json.loads(entry["message"])["message"]
        if msg["method"] == "Network.requestWillBeSent":
            urls.append(msg["params"]["request"]["url"])
    assert urls, "the network log is empty"
    foreign = [u for u in urls if urllib.parse.urlsplit(u).scheme in ("http", "https", "ws", "wss")
               and urllib.parse.urlsplit(u).netloc != origin]
    assert not foreign, foreign


def test_with_an_api_key_the_page_asks_for_it(browser, sea_serve_binary):
    with Server(sea_serve_binary, "--api-key", "s3cret") as server:
        base = f"http://{server.http}"
        browser.get(f"{base}/")
        browser.execute_script("sessionStorage.clear();")
        browser.get(f"{base}/")
        WebDriverWait(browser, WAIT).until(lambda d: d.find_element(By.ID, "key-form").is_displayed())
        browser.find_element(By.ID, "key-input").send_keys("s3cret", Keys.ENTER)
        WebDriverWait(browser, WAIT).until(lambda d: d.find_element(By.ID, "model-name").text.startswith("sea-tiny"))
        upload(browser, GOLDEN)
        WebDriverWait(browser, WAIT).until(lambda d: len(captions(d)) == 5)


def test_the_page_can_be_turned_off(sea_serve_binary):
    with Server(sea_serve_binary, "--ui", "false") as server:
        for path in ("/", "/docs/"):
            assert status(f"http://{server.http}{path}") == 404, path


def test_the_page_is_small():
    assets = REPO / "src" / "ui" / "assets"
    total = sum(p.stat().st_size for p in assets.iterdir())
    assert total <= 150 * 1024, total
