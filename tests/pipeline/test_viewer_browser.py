"""The viewer in a real browser: Debian's headless Chromium driven by selenium (chromedriver).

The page loads, tiles arrive, the screenshot shows the map's colours where the store has them,
a click shows the full-resolution value, regions answer a hover and the method switcher swaps
the map. Skipped (with the reason) where chromium, chromium-driver or selenium are missing;
CI installs them (notes/ci-server.sh). ``FURNACE_SCREENSHOT_DIR`` keeps the screenshots.
"""

from __future__ import annotations

import io
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

try:
    from tests.pipeline.test_server import PIXEL_Z_M, SHAPE, Z_MIN_M, build_store, running
except ImportError:  # pytest's rootdir-less import mode
    from test_server import PIXEL_Z_M, SHAPE, Z_MIN_M, build_store, running  # type: ignore

from furnace_wall.pipeline.server import create_app
from furnace_wall.tasks.colormap import colorize

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None or CHROMEDRIVER is None,
    reason="needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)")
webdriver = pytest.importorskip("selenium.webdriver",
                                reason="needs selenium (pip install selenium)")

from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import Select, WebDriverWait  # noqa: E402

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
         "--window-size=1280,800"]
PT = 2 * math.pi / SHAPE[1]


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("viewer")
    levels = build_store(root / "bf1.zarr")
    build_store(root / "other.zarr", shape=(300, 100))
    return root, levels


@pytest.fixture(scope="module")
def server(stores):
    root, levels = stores
    with running(create_app([str(root / "bf1.zarr"), str(root / "other.zarr")])) as url:
        yield url, levels


@pytest.fixture(scope="module")
def browser():
    profile = tempfile.mkdtemp(prefix="chromium-profile-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in [*FLAGS, f"--user-data-dir={profile}"]:
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def screenshot(driver, name: str) -> np.ndarray:
    png = driver.get_screenshot_as_png()
    keep = os.environ.get("FURNACE_SCREENSHOT_DIR")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        (Path(keep) / name).write_bytes(png)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def page_point(driver, theta_rad: float, z_m: float) -> tuple[float, float]:
    """Viewport position (CSS px, unrounded: Leaflet's latLngToContainerPoint rounds) of a map
    position."""
    return tuple(driver.execute_script(
        "const v = window.furnaceViewer, m = v.map, ll = v.latLngOf(arguments[0], arguments[1]),"
        " p = m.project(ll, m.getZoom()).subtract(m.getPixelOrigin())"
        ".subtract(m.containerPointToLayerPoint([0, 0])),"
        " r = document.getElementById('map').getBoundingClientRect();"
        "return [r.left + p.x, r.top + p.y];", theta_rad, z_m))


def click_at(driver, x: float, y: float) -> None:
    body = driver.find_element(By.TAG_NAME, "body")
    r = body.rect
    ActionChains(driver).move_to_element_with_offset(
        body, int(round(x - r["width"] / 2)), int(round(y - r["height"] / 2))).click().perform()


def open_page(driver, url: str) -> None:
    """A fresh page load (a new hash alone on the same page would not reload it)."""
    driver.get("about:blank")
    driver.get(url)


def wait_tiles(driver, at_least: int = 1) -> None:
    WebDriverWait(driver, 60).until(lambda d: d.execute_script(
        "return document.querySelectorAll('#map img.leaflet-tile-loaded').length") >= at_least
        and d.execute_script("return !document.querySelector('#map img.leaflet-tile:not("
                             ".leaflet-tile-loaded)')"))


def wait_value(driver, previous: str | None = None) -> dict:
    def ready(d):
        el = d.find_element(By.ID, "value")
        key = el.get_attribute("data-difference-m")
        # "" is what an earlier click outside the map left: not this click's answer yet
        return key not in (None, "", previous) and {"text": el.text, "diff": key,
                                                 "row": el.get_attribute("data-row"),
                                                 "col": el.get_attribute("data-col")}
    return WebDriverWait(driver, 30).until(ready)


def test_viewer_shows_the_map_values_and_regions(server, browser):
    url, levels = server
    level0 = levels[0]
    d = browser
    open_page(d, url + "/#f=bf1&m=nominal")
    wait_tiles(d)
    srcs = d.execute_script("return Array.from(document.querySelectorAll('#map img.leaflet-tile'))"
                            ".map(i => i.getAttribute('src'))")
    assert srcs
    assert all(s.startswith("furnaces/bf1/nominal/tiles/") for s in srcs)
    assert d.execute_script("return document.body.dataset.tileErrors") is None
    assert [o.text for o in Select(d.find_element(By.ID, "furnace")).options] == ["bf1", "other"]
    assert Select(d.find_element(By.ID, "method")).first_selected_option.text == "nominal"
    legend = d.find_element(By.ID, "legend").text
    assert "+5" in legend
    assert "wearing" in legend
    assert "scaffolding" in legend
    assert "height z (m)" in d.find_element(By.ID, "yaxis").text
    assert "arc length at R = 3.00 m" in d.find_element(By.ID, "xaxis").text

    # the screenshot shows the map: wearing red at the bump, scaffolding blue at the other
    wear = ((500 + 0.5) * PT, Z_MIN_M + 200.5 * PIXEL_Z_M)
    scaf = ((1400 + 0.5) * PT, Z_MIN_M + 500.5 * PIXEL_Z_M)
    healthy = ((1700 + 0.5) * PT, Z_MIN_M + 100.5 * PIXEL_Z_M)
    img = screenshot(d, "viewer-nominal.png")
    ratio = d.execute_script("return window.devicePixelRatio")
    for (theta, z), check in [(wear, lambda p: p[0] > 200 and p[1] < 120 and p[2] < 80),
                              (scaf, lambda p: p[2] > 200 and p[0] < 60),
                              (healthy, lambda p: p[1] > 150 and p[0] < 100 and p[2] < 100)]:
        x, y = page_point(d, theta, z)
        patch = img[int(y * ratio) - 1:int(y * ratio) + 2, int(x * ratio) - 1:int(x * ratio) + 2]
        assert check(patch.reshape(-1, 3).mean(axis=0)), (theta, z, patch.reshape(-1, 3))

    # a click shows the full-resolution value there
    click_at(d, *page_point(d, *wear))
    v = wait_value(d)
    row, col = int(v["row"]), int(v["col"])
    assert abs(row - 200) <= 3
    assert abs(col - 500) <= 3
    assert float(v["diff"]) == pytest.approx(float(level0[row, col]), abs=1e-6)
    assert float(v["diff"]) > 0.04
    assert "cm" in v["text"]
    assert "wearing" in v["text"]
    assert "z 3.5" in v["text"]

    # outside the map
    x, y = page_point(d, 1.0, Z_MIN_M - 0.5)
    click_at(d, x, y)
    WebDriverWait(d, 10).until(lambda dd: "outside the map" in dd.find_element(By.ID, "value").text)

    # a region answers a hover with its area and volume
    x, y = page_point(d, 1.5, 3.0)  # inside region 1's box, near its corner
    ActionChains(d).move_to_element_with_offset(
        d.find_element(By.TAG_NAME, "body"),
        int(round(x - d.find_element(By.TAG_NAME, "body").rect["width"] / 2)),
        int(round(y - d.find_element(By.TAG_NAME, "body").rect["height"] / 2))).perform()
    tip = WebDriverWait(d, 10).until(
        lambda dd: dd.find_elements(By.CSS_SELECTOR, ".leaflet-tooltip"))
    assert "Wearing #1" in tip[0].text
    assert "area 0.350 m" in tip[0].text
    assert "volume 0.0074 m" in tip[0].text
    screenshot(d, "viewer-region.png")

    # the method switcher swaps the tiles: scaffolding where nominal had wearing
    Select(d.find_element(By.ID, "method")).select_by_visible_text("robust")
    WebDriverWait(d, 30).until(lambda dd: dd.execute_script(
        "return Array.from(document.querySelectorAll('#map img.leaflet-tile-loaded'))"
        ".some(i => i.getAttribute('src').includes('/robust/'))"))
    wait_tiles(d)
    time.sleep(0.3)  # the fade-in of the last tiles
    click_at(d, *page_point(d, *wear))
    v = wait_value(d, previous=v["diff"])
    assert float(v["diff"]) < -0.04
    assert "scaffolding" in v["text"]
    img = screenshot(d, "viewer-robust.png")
    x, y = page_point(d, *scaf)
    p = img[int(y * ratio), int(x * ratio)]
    assert p[0] > 200
    assert p[2] < 80

    severe = [e for e in d.get_log("browser") if e["level"] == "SEVERE"]
    assert severe == []


def test_native_zoom_pixels_sit_where_the_formulas_say(server, browser):
    """At full resolution one screen pixel is one map pixel: the screenshot's colour at the
    position of map pixel (row, col) is that pixel's colour, and a click there reads it."""
    url, levels = server
    level0 = levels[0]
    d = browser
    open_page(d, url + "/#f=bf1&m=nominal&v=0.01")  # 1 cm range: the 3 mm ripple spans many colours
    wait_tiles(d)
    if d.execute_script("return window.devicePixelRatio") != 1:
        pytest.skip("needs a device pixel ratio of 1")
    row, col = 401, 1203
    theta, z = (col + 0.5) * PT, Z_MIN_M + (row + 0.5) * PIXEL_Z_M
    d.execute_script("const v = window.furnaceViewer; v.map.setView(v.latLngOf(arguments[0], "
                     "arguments[1]), arguments[2], {animate: false});", theta, z, 3)
    wait_tiles(d)
    time.sleep(0.5)  # tile fade-in
    img = screenshot(d, "viewer-native-zoom.png")
    checked = 0
    for dr in (-2, 0, 3):
        for dc in (-3, 0, 2):
            r, c = row + dr, col + dc
            x, y = page_point(d, (c + 0.5) * PT, Z_MIN_M + (r + 0.5) * PIXEL_Z_M)
            want = colorize(level0[r:r + 1, c:c + 1], vmax_m=0.01)[0, 0, :3].astype(int)
            got = img[int(math.floor(y)), int(math.floor(x))].astype(int)
            assert np.abs(got - want).max() <= 2, (r, c, got, want)
            checked += 1
    assert checked == 9
    # one zoom further a map pixel is 2 x 2 screen pixels: a click lands inside it, not on an edge
    d.execute_script("window.furnaceViewer.map.setZoom(4, {animate: false});")
    wait_tiles(d)
    click_at(d, *page_point(d, theta, z))
    v = wait_value(d)
    assert (int(v["row"]), int(v["col"])) == (row, col)
    assert float(v["diff"]) == pytest.approx(float(level0[row, col]), abs=1e-7)


def test_viewer_with_tokens(stores, browser, tmp_path):
    """A tokens server: the page asks for a token, then fetches tiles with it."""
    root, _ = stores
    tokens = tmp_path / "tokens.toml"
    tokens.write_text('[tokens]\n"viewer-token-0001" = ["other"]\n')
    with running(create_app([str(root / "bf1.zarr"), str(root / "other.zarr")],
                            str(tokens))) as url:
        d = browser
        open_page(d, url + "/")
        WebDriverWait(d, 20).until(lambda dd: dd.find_element(By.ID, "token-dialog").is_displayed())
        d.find_element(By.ID, "token-input").send_keys("viewer-token-0001")
        d.find_element(By.ID, "token-ok").click()
        wait_tiles(d)
        assert [o.text for o in Select(d.find_element(By.ID, "furnace")).options] == ["other"]
        srcs = d.execute_script("return Array.from(document.querySelectorAll("
                                "'#map img.leaflet-tile-loaded')).map(i => i.src)")
        assert srcs
        assert all(s.startswith("blob:") for s in srcs)
        screenshot(d, "viewer-token.png")
        x, y = page_point(d, 1.0, Z_MIN_M + 1.0)
        click_at(d, x, y)
        v = wait_value(d)
        assert v["row"] == "100"
