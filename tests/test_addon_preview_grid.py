"""The viewport proxy's grids (cvr_addon.preview_grid.proxy_grids) against CVR's model of
each transfer function, without Blender."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import CvrSettingsError
from core.render.transfer import TransferFunction
from cvr_addon import preview_grid

D = np.linspace(0.0, 1.0, 24, dtype=np.float32).reshape(2, 3, 4)


def test_xray_emits_k_d_and_absorbs_nothing():
    g = preview_grid.proxy_grids(D, TransferFunction("xray", 3.0), voxel_length=2.0)
    np.testing.assert_allclose(g["density"], 1.5 * D, rtol=1e-6)
    np.testing.assert_allclose(g["emission"], np.repeat(1.5 * D[..., None], 3, -1), rtol=1e-6)
    assert not g["absorption"].any()


def test_exponential_extinction_is_k_d_per_voxel_and_emission_is_colour_times_it():
    g = preview_grid.proxy_grids(D, TransferFunction("exponential", 4.0), voxel_length=0.5)
    np.testing.assert_allclose(g["absorption"], 8.0 * D, rtol=1e-5)
    np.testing.assert_allclose(g["density"], g["absorption"])
    np.testing.assert_allclose(g["emission"], (D * 8.0 * D)[..., None].repeat(3, -1), rtol=1e-5)
    assert {a.dtype for a in g.values()} == {np.dtype(np.float32)}
    assert g["emission"].shape == D.shape + (3,)


def test_opaque_cells_are_capped_and_a_colour_table_colours_the_emission():
    g = preview_grid.proxy_grids(D, TransferFunction("linear", 10.0), voxel_length=1.0)
    assert g["absorption"].max() == preview_grid.SIGMA_MAX and np.isfinite(g["emission"]).all()
    red = np.tile(np.float32([1.0, 0.0, 0.0]), (4, 1))
    tf = TransferFunction("table", 1.0, opacity_table=np.full(4, 0.5, "f4"), color_table=red)
    g = preview_grid.proxy_grids(D, tf, voxel_length=1.0)
    np.testing.assert_allclose(g["absorption"], np.log(2.0), rtol=1e-5)
    assert not g["emission"][..., 1:].any() and (g["emission"][..., 0] > 0).all()


def test_point_colours_follow_the_table_and_grey_kinds_and_xray_is_normalised():
    ramp = np.stack([np.linspace(0, 1, 5), np.zeros(5), np.linspace(1, 0, 5)], -1)
    tf = TransferFunction("table", 1.0, opacity_table=np.full(5, 0.5, "f4"), color_table=ramp)
    c = preview_grid.point_colours(D, tf)
    assert c.shape == D.shape + (3,) and c.dtype == np.float32
    np.testing.assert_allclose(c[..., 0], D, atol=1e-6)  # red rises with D, blue falls
    np.testing.assert_allclose(c[..., 2], 1.0 - D, atol=1e-6)
    assert not c[..., 1].any()
    grey = preview_grid.point_colours(D, TransferFunction("exponential", 4.0))
    np.testing.assert_allclose(grey, np.repeat(D[..., None], 3, -1), atol=1e-6)
    xray = preview_grid.point_colours(0.5 * D, TransferFunction("xray", 3.0))
    np.testing.assert_allclose(xray, np.repeat(D[..., None], 3, -1), atol=1e-6)
    empty = preview_grid.point_colours(np.zeros((2, 2, 2), "f4"), TransferFunction("xray", 1.0))
    assert not empty.any()


def test_vdb_order_keeps_the_channel_axis_last():
    rgb = np.arange(2 * 3 * 4 * 3).reshape(2, 3, 4, 3)
    assert preview_grid.vdb_array(rgb).shape == (4, 3, 2, 3)
    assert preview_grid.vdb_array(rgb)[3, 2, 1].tolist() == rgb[1, 2, 3].tolist()


def test_a_voxel_length_that_is_not_positive_is_refused():
    with pytest.raises(CvrSettingsError, match="voxel length 0.0 is not > 0"):
        preview_grid.proxy_grids(D, TransferFunction("xray", 1.0), voxel_length=0.0)
