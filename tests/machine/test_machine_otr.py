"""OTR image processing against synthetic images with a known beam size (pure numpy, no EPICS)."""

from __future__ import annotations

import numpy as np
import pytest
from multipoint_emittance.machine.otr import (
    BadImage,
    average_subtracted,
    beam_size_px,
    border_level,
    fit_gaussian_linear,
    image_from_array,
)


def _image(rng, sx, sy, h=96, w=128, amp=1500.0, noise=8.0, cx=70.3, cy=44.6):
    yy, xx = np.mgrid[0:h, 0:w]
    background = 100.0 + 0.2 * xx - 0.1 * yy
    beam = amp * np.exp(-0.5 * ((xx - cx) / sx) ** 2 - 0.5 * ((yy - cy) / sy) ** 2)
    return background + beam + rng.normal(0, noise, (h, w)), background


@pytest.mark.parametrize("sx, sy", [(6.0, 4.0), (2.5, 11.0), (15.0, 20.0)])
def test_sizes_of_a_synthetic_gaussian_are_recovered_within_their_errors(sx, sy):
    rng = np.random.default_rng(7)
    frames, background = zip(*[_image(rng, sx, sy) for _ in range(4)])
    fx, fy = beam_size_px(average_subtracted(list(frames), background[0]))
    for fit, true in ((fx, sx), (fy, sy)):
        assert abs(fit.sigma - true) < max(4 * fit.sigma_err, 1e-3 * true)
        assert 0 < fit.sigma_err < 0.02 * true


def test_linear_background_is_fitted_not_biasing_the_width():
    u = np.arange(200.0)
    rng = np.random.default_rng(3)
    profile = 50.0 + 0.8 * u + 400.0 * np.exp(-0.5 * ((u - 120.0) / 9.0) ** 2) + rng.normal(0, 2.0, u.size)
    fit = fit_gaussian_linear(profile)
    assert abs(fit.sigma - 9.0) < 4 * fit.sigma_err
    assert abs(fit.center - 120.0) < 0.2 and abs(fit.slope - 0.8) < 0.02


def test_border_background_when_no_background_image():
    rng = np.random.default_rng(5)
    img, _ = _image(rng, 5.0, 5.0)
    flat = img - img.mean() + 300.0
    assert abs(border_level(np.full((20, 30), 42.0), 3) - 42.0) < 1e-12
    fx, fy = beam_size_px(average_subtracted([flat], None, border_px=4))
    assert abs(fx.sigma - 5.0) < 0.2 and abs(fy.sigma - 5.0) < 0.2


def test_bad_beam_and_corrupted_frames_are_rejected_with_a_reason():
    rng = np.random.default_rng(11)
    with pytest.raises(BadImage, match="signal-to-noise"):
        beam_size_px(rng.normal(0, 8, (96, 128)))
    with pytest.raises(BadImage, match="bad beam"):
        beam_size_px(rng.uniform(0, 4095, (96, 128)))
    with pytest.raises(BadImage, match="corrupted image: 100 pixels, expected 10x20=200"):
        image_from_array(np.zeros(100), 10, 20)
    with pytest.raises(BadImage, match="non-finite"):
        image_from_array(np.full(200, np.nan), 10, 20)


def test_row_and_column_order():
    img = np.arange(12.0).reshape(3, 4)
    assert np.array_equal(image_from_array(img.ravel(), 4, 3, "C"), img)
    assert np.array_equal(image_from_array(img.T.ravel(), 4, 3, "F"), img)


def test_one_corrupted_frame_among_good_ones_is_caught():
    from multipoint_emittance.machine.otr import average_of_good_frames

    rng = np.random.default_rng(2)
    frames, backgrounds = zip(*[_image(rng, 6.0, 4.0) for _ in range(4)])
    good = average_of_good_frames(list(frames), backgrounds[0])
    assert abs(beam_size_px(good)[0].sigma - 6.0) < 0.1
    bad = list(frames)
    bad[2] = rng.uniform(0, 4095, bad[2].shape)
    with pytest.raises(BadImage, match=r"bad beam .*\(frame 3 of 4\)"):
        average_of_good_frames(bad, backgrounds[0])
