"""The start law of ``hjb_jax.element.env.sample_state``: uniform in the training disc outside ``S``
with probability ``1 - near_fraction``, else uniform in the band ``0 < d < near_band`` (in the
disc). The expected figures are areas measured on a fine lattice of the disc, independently of
how the sampler draws its candidates."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax.element import env as envlib
from hjb_jax.element.geometry import Circle, Rectangle

N = 40_000


def _areas(shape, radius, band, h=0.01):
    """Lattice areas of ``S^c`` in the disc, of the band, of the band's ``x > 0`` half and of its
    inner half ``d < band / 2`` (a start law bunched toward the boundary, or away, moves it)."""
    g = np.arange(-radius, radius + h / 2, h)
    X, Y = np.meshgrid(g, g, indexing="ij")
    p = np.stack([X.ravel(), Y.ravel()], 1)
    p = p[np.linalg.norm(p, axis=1) <= radius]
    d = np.asarray(shape.sdf(jnp.asarray(p, jnp.float32)))
    out, inb = d > 0, (d > 0) & (d < band)
    return {"out": out.sum(), "band": inb.sum(), "band_right": (inb & (p[:, 0] > 0)).sum(),
            "band_inner": (inb & (d < band / 2)).sum()}


@pytest.mark.parametrize("shape", [Rectangle(4.0, 2.0), Rectangle(8.0, 0.4), Circle(1.0)],
                         ids=["rect4x2", "thin8x0.4", "circle"])
@pytest.mark.parametrize("near", [0.3, 1.0])
def test_starts_follow_the_stated_law(shape, near):
    radius, band = 5.5, 1.0
    params = envlib.EnvParams(shape, domain_radius=radius, near_fraction=near, near_band=band)
    x = np.asarray(jax.jit(jax.vmap(envlib.sample_state, (None, 0)))(
        params, jax.random.split(jax.random.PRNGKey(7), N)))
    d = np.asarray(shape.sdf(jnp.asarray(x)))
    assert np.all(np.isfinite(x)) and np.all(d > 0), "a start inside S"
    assert np.all(np.linalg.norm(x, axis=1) <= radius * (1 + 1e-6)), "a start outside the disc"
    a = _areas(shape, radius, band)
    p_band = near + (1 - near) * a["band"] / a["out"]
    inb = d < band
    se = np.sqrt(p_band * (1 - p_band) / N) + 1e-9
    assert abs(inb.mean() - p_band) < 4.5 * se + 2e-3, (inb.mean(), p_band)
    # uniform inside the band: its x > 0 half and its inner half carry their share of its area
    xb, db = x[inb], d[inb]
    for frac, sel in ((a["band_right"] / a["band"], xb[:, 0] > 0), (a["band_inner"] / a["band"], db < band / 2)):
        se = np.sqrt(frac * (1 - frac) / len(xb)) + 1e-9
        assert abs(sel.mean() - frac) < 4.5 * se + 2e-3, (sel.mean(), frac)
