"""The view in a real browser: headless Chromium (Debian's ``chromium``, software WebGL) opens
the page twice, on the same moment of a replayed verification seed, without and with what the
arms hold.  The two screenshots differ inside the 3-D canvas, in the arms' colours (not only in
the panel).  ``COSPACE_VIEW_SHOT=FILE`` keeps the screenshot with reservations (README's)."""

from __future__ import annotations

import colorsys
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
import viser
from matplotlib import image

from cospace.protocol import messages as m
from cospace.robots.cell import load_cell
from cospace.server.core.cell_model import CellModel
from cospace.server.harness.verify import trace_scenario
from cospace.server.view.geometry import CellGeometry
from cospace.server.view.palette import arm_colour
from cospace.server.view.render import ViewRenderer
from cospace.server.view.replay import Clearance, ReplayCursor, load_trace
from cospace.server.view.scene_model import ViewModel

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CELLS = Path(__file__).resolve().parents[3] / "deploy" / "cells"
WINDOW = (1280, 800)
SEED = 8
"""The verification seed replayed (paper cell, allocation)."""
CANVAS_RIGHT = 930
"""Pixels left of this are the 3-D canvas (viser's panel is on the right, from ~945 px)."""

pytestmark = pytest.mark.skipif(
    CHROMIUM is None,
    reason="no chromium on this machine: apt-get install -y chromium (.ci/run does)",
)

FloatImage = npt.NDArray[np.float32]


def screenshot(url: str, out: Path, budget_ms: int = 25_000) -> FloatImage:
    """A screenshot of ``url`` by headless Chromium, as an (h, w, 3) array in 0..1.

    Chromium is started once more, with a fresh profile, if it has not written the screenshot
    within :data:`SHOT_TIMEOUT_S` (seen once beside the whole suite on two busy cores: a
    headless Chromium that never finished its virtual-time budget)."""
    for attempt in range(2):
        try:
            return _screenshot_once(url, out, budget_ms)
        except subprocess.TimeoutExpired:
            if attempt == 1:
                raise
    raise AssertionError("unreachable")


SHOT_TIMEOUT_S = 150
"""Wall seconds one headless Chromium may take for a screenshot."""


def _screenshot_once(url: str, out: Path, budget_ms: int) -> FloatImage:
    assert CHROMIUM is not None
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run(
            [
                CHROMIUM,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                f"--user-data-dir={profile}",
                f"--window-size={WINDOW[0]},{WINDOW[1]}",
                f"--virtual-time-budget={budget_ms}",
                f"--screenshot={out}",
                url,
            ],
            check=True,
            capture_output=True,
            timeout=SHOT_TIMEOUT_S,
        )
    img = image.imread(str(out))
    return np.asarray(img[..., :3], dtype=np.float32)


def _hue_count(img: FloatImage, mask: npt.NDArray[np.bool_], rgb: tuple[int, int, int]) -> int:
    """Pixels under ``mask`` of the hue of ``rgb`` (within 12 degrees, not grey)."""
    target = colorsys.rgb_to_hsv(*(c / 255 for c in rgb))[0]
    px = img[mask]
    mx, mn = px.max(axis=1), px.min(axis=1)
    sat = (mx - mn) / np.maximum(mx, 1e-6)
    hsv_h = np.array([colorsys.rgb_to_hsv(*p)[0] for p in px[sat > 0.15]])
    if hsv_h.size == 0:
        return 0
    d = np.abs(hsv_h - target)
    return int(np.count_nonzero(np.minimum(d, 1 - d) < 12 / 360))


def _arm_pixels(a: FloatImage, b: FloatImage) -> tuple[list[int], npt.NDArray[np.bool_]]:
    """Pixels of each arm's colour among those inside the canvas that differ between ``a``
    (without reservations) and ``b`` (with), and that mask."""
    changed = np.abs(a - b).max(axis=2) > 0.08
    canvas = np.zeros_like(changed)
    canvas[:, :CANVAS_RIGHT] = True
    canvas[:170, :330] = False  # viser's "software WebGL" notice, top left
    inside = changed & canvas
    return [_hue_count(b, inside, arm_colour(i)) for i in range(2)], inside


def test_reservations_show_in_the_canvas_in_the_arms_colours(tmp_path: Path) -> None:
    config = load_cell(CELLS / "paper.toml")
    cell = CellModel(config)
    trace_path = tmp_path / "seed.jsonl"
    trace_scenario(config, CELLS / "paper.toml", SEED, trace_path, cell=cell)
    trace = load_trace(trace_path)
    # the moment the arm that holds less holds the most (seed 8: ~900 elements each)
    cursor = ReplayCursor(trace, cell.grid.count)
    best_t, best = 0.0, -1
    for it in trace.items:
        if isinstance(it, m.ReservationsEvent) and it.t > 0:
            vm = cursor.seek(it.t)
            held = min(vm.reserved(a).size for a in ("arm1", "arm2"))
            if held > best:
                best_t, best = it.t, held
    assert best > 300, "no moment where both arms hold elements"
    with_res = ReplayCursor(trace, cell.grid.count).seek(best_t)
    without = ViewModel(("arm1", "arm2"), cell.grid.count)
    for it in trace.items:
        if it.t > best_t:
            break
        if not isinstance(it, m.ReservationsEvent | Clearance):
            without.apply(it)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        renderer = ViewRenderer(server, cell, CellGeometry(config), title="cospace · paper")
        url = f"http://127.0.0.1:{server.get_port()}/"
        renderer.render(without, f"replay of verify seed {SEED} at t = {best_t:.2f} s")
        a = screenshot(url, tmp_path / "without.png")
        renderer.render(with_res, f"replay of verify seed {SEED} at t = {best_t:.2f} s")
        assert renderer.voxels["arm1"] > 0 and renderer.voxels["arm2"] > 0
        # Chromium's virtual time runs ahead of the websocket when the host is busy: a shot can
        # be taken before the page has every mesh the server sent (seen once beside the suite:
        # arm1's boxes drawn, arm2's not yet; and once, in a fresh-clone CI run, in all three
        # shots).  The scene is static here, so a shot that lacks an arm's colour is taken
        # again (at most five shots, a second apart); the last one is judged.
        for attempt in range(5):
            if attempt:
                time.sleep(1.0)
            b = screenshot(url, tmp_path / "with.png")
            assert a.shape == b.shape == (WINDOW[1], WINDOW[0], 3)
            counts, inside = _arm_pixels(a, b)
            if min(counts) > 300:
                break
    finally:
        server.stop()
    assert np.count_nonzero(inside) > 2000, np.count_nonzero(inside)
    for arm, n in zip(("arm1", "arm2"), counts, strict=True):
        assert n > 300, (arm, n)
    keep = os.environ.get("COSPACE_VIEW_SHOT")
    if keep:
        shutil.copyfile(tmp_path / "with.png", keep)
