"""``vggt-align view``: the data it shows (no browser), and the page in a real headless Chromium
(Debian's, through playwright, WebGL on SwiftShader): it loads, its WebGL canvas draws the scene,
viser sees the client, and the console shows no error."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from export_fixtures import small_run  # noqa: F401 - fixture

from vggt_align import evaluation
from vggt_align.view.data import PointPool, load_view_runs, visible_points

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--disable-default-apps"]


def test_the_percentile_and_the_budget_choose_the_points():
    rng = np.random.default_rng(0)
    conf = rng.uniform(1, 10, 10000).astype(np.float32)
    pool = PointPool(xyz=rng.normal(size=(10000, 3)).astype(np.float32), rgb=np.zeros((10000, 3), np.uint8),
                     conf=conf, chunk=np.repeat(np.arange(10), 1000).astype(np.int32))
    assert len(visible_points(pool, 0, 10**9)) == 10000
    top = visible_points(pool, 75, 10**9)
    assert len(top) == pytest.approx(2500, abs=2) and conf[top].min() >= np.percentile(conf, 75)
    few = visible_points(pool, 75, 300)
    assert np.array_equal(few, top[:300])                        # the budget keeps the first of the pool's order
    assert set(pool.chunk[visible_points(pool, 0, 10**9, chunk=3)]) == {3}


@pytest.fixture(scope="module")
def two_runs(small_run, tmp_path_factory):  # noqa: F811
    from vggt_align.realign import realign

    sgia = tmp_path_factory.mktemp("sgia") / "run"
    realign(small_run.chunks, sgia, sgia=True, camera_height=1.65, pcd=False)
    runs, gt = load_view_runs([sgia, small_run.run], gt=small_run.gt, labels=["sgia", "host"], pool=50000)
    return runs, gt


def test_view_runs_are_in_the_ground_truths_frame_with_their_numbers(two_runs, small_run):  # noqa: F811
    runs, gt = two_runs
    sgia, host = runs
    assert len(sgia.points) == 50000 and host.points is None      # the first run's points only
    for run in runs:
        ev = evaluation.evaluate_trajectory(gt, evaluation.align_poses(gt, run.cam_to_world)[0],
                                            chunk_ranges=run.windows)
        assert run.ate == pytest.approx(ev["ate_rmse"], rel=1e-6)  # alignment into the GT frame is the ATE's
        assert [n.scale_ratio for n in run.numbers] == pytest.approx(ev["scale_ratios"], rel=1e-6)
        assert np.sqrt(np.mean(np.sum((run.centres - gt[:, :3, 3]) ** 2, axis=1))) == pytest.approx(run.ate, rel=1e-6)
        assert len(run.seams) == run.n_chunks - 1 and all(d is not None and d > 0 for _, d in run.seams)
    # the points lie along the drive (GT frame): each is within 30 m of a true camera centre
    d = np.linalg.norm(sgia.points.xyz[::50, None, :] - gt[None, ::5, :3, 3], axis=2).min(axis=1)
    assert np.percentile(d, 99) < 30
    assert sorted(sgia.thumbnails) == list(range(60)) and sgia.thumbnails[0].dtype == np.uint8   # one per frustum


def test_the_viewer_builds_its_scene(two_runs):
    pytest.importorskip("viser")
    from vggt_align.view.app import ViewerApp

    runs, gt = two_runs
    app = ViewerApp(runs, gt, port=0, budget=20000)
    try:
        assert app.update_points() == 20000
        app.percentile.value = 90.0
        assert app.update_points() == 5000
        app.chunk.value = "chunk 2"
        app.only_chunk.value = True
        n = app.update_points()
        assert 0 < n < 5000
        assert "| sgia |" in app.numbers.content and "| host |" in app.numbers.content
        hidden = sum(not h.visible for k, hs in app._frustums.items() for h in hs)
        assert hidden == sum(len(hs) for k, hs in app._frustums.items() if k != 2)

        class Camera:
            position = look_at = up_direction = None

        class Client:
            camera = Camera()

        client = Client()
        app.fly_to(client, 12)                       # what a click on frame 12's frustum does
        T = runs[0].cam_to_world[12]
        assert np.allclose(client.camera.position, T[:3, 3])
        ahead = np.asarray(client.camera.look_at) - T[:3, 3]
        assert np.allclose(ahead / np.linalg.norm(ahead), T[:3, 2])      # looking where the camera looks
    finally:
        app.stop()


def _browser():
    if not CHROMIUM.is_file():
        msg = f"Debian's chromium is not installed at {CHROMIUM} (.ci/run installs it: apt-get install chromium)"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return pytest.importorskip("playwright.sync_api")


def render_in_chromium(app, screenshot: Path | None = None, timeout: float = 60.0, size=(960, 600)) -> dict:
    """Open the viewer in headless Chromium, wait until its canvas shows the scene; the page's
    console errors, the canvas's pixel variance, the clients viser saw and the seconds it took."""
    sync_api = _browser()
    errors: list[str] = []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": size[0], "height": size[1]})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            t0 = time.perf_counter()
            page.goto(f"http://127.0.0.1:{app.port}")
            canvas = page.wait_for_selector("canvas", timeout=timeout * 1000)
            variance, clients = 0.0, {}
            while time.perf_counter() - t0 < timeout:
                clients = app.server.get_clients()
                png = canvas.screenshot()
                variance = _variance(png)
                if clients and variance > 100.0:
                    break
                time.sleep(0.5)
            seconds = time.perf_counter() - t0
            time.sleep(1.0)
            if screenshot is not None:
                for button in page.query_selector_all("[class*=Notification] button"):   # viser's notices
                    button.click()
                time.sleep(0.5)
                page.screenshot(path=str(screenshot))
        finally:
            browser.close()
    return {"errors": errors, "variance": variance, "clients": len(clients), "seconds": seconds}


def _variance(png: bytes) -> float:
    import io

    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float64)
    return float(a.var())


def test_the_page_renders_in_headless_chromium(two_runs, tmp_path):
    pytest.importorskip("viser")
    from vggt_align.view.app import ViewerApp

    runs, gt = two_runs
    app = ViewerApp(runs, gt, port=0, budget=50000)
    try:
        r = render_in_chromium(app, screenshot=tmp_path / "view.png")
    finally:
        app.stop()
    assert r["clients"] >= 1
    assert r["variance"] > 100.0                     # the WebGL canvas is not blank
    assert r["errors"] == []
    assert (tmp_path / "view.png").stat().st_size > 10000
