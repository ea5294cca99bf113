"""Image strips of closed-loop episodes."""

import numpy as np

from r2se.closedloop.runner import ClosedLoopConfig, run_closed_loop
from r2se.eval.baselines import constant_velocity


def test_image_strip_shows_the_plan(tmp_path):
    from PIL import Image

    from r2se.closedloop.show import strip

    r = run_closed_loop("highway", 5, constant_velocity, ClosedLoopConfig(duration_s=3.0))
    assert len(r.plans) == r.replans == 7 and all(p.shape == (9, 3) for _, p in r.plans)
    assert [f for f, _ in r.plans] == list(range(20, 51, 5))
    px = np.asarray(Image.open(strip(r.log, tmp_path / "a.png", plans=r.plans, route_xy=r.log.ego[:, :2])).convert("RGB"))
    green = (np.abs(px.astype(int) - [0x2C, 0xA0, 0x2C]).sum(axis=-1) < 30).sum()  # tab:green, the plan
    px0 = np.asarray(Image.open(strip(r.log, tmp_path / "b.png")).convert("RGB"))
    panels = slice(0, int(0.9 * px0.shape[0]))  # above the legend (which shows the plan's colour too)
    green0 = (np.abs(px0[panels].astype(int) - [0x2C, 0xA0, 0x2C]).sum(axis=-1) < 30).sum()
    assert green > 50 and green0 == 0


def test_gif_has_one_frame_per_replan(tmp_path):
    from PIL import Image

    from r2se.closedloop.show import gif

    r = run_closed_loop("highway", 5, constant_velocity, ClosedLoopConfig(duration_s=3.0))
    path = gif(r.log, tmp_path / "a.gif", plans=r.plans, route_xy=r.log.ego[:, :2])
    im = Image.open(path)
    assert im.n_frames == len(range(20, len(r.log.t), 5)) == 7  # frames 20, 25, ..., 50: one per replan
    assert not list(tmp_path.glob(".*tmp*"))  # written to a temporary file, then renamed
