import numpy as np
import pytest

from photoforce import windows as wi


def _ring_lattice(r_in, r_out, keep=None):
    x, y = (a.ravel() for a in np.meshgrid(np.arange(-50.0, 51.0), np.arange(-50.0, 51.0)))
    rho = np.hypot(x, y)
    inside = (rho > r_in) & (rho < r_out) if keep is None else keep(x, y, rho)
    return x[inside] + 100.0, y[inside] + 200.0


def test_annulus_distance_width_area_and_sectors():
    ring = wi.annulus((1.0, 2.0), 10.0, 14.0)
    d = ring.distance(np.array([1.0, 13.0, 16.0, 1.0]), np.array([2.0, 2.0, 2.0, 14.5]))
    np.testing.assert_allclose(d, [-10.0, 2.0, -1.0, 1.5])
    assert ring.width() == pytest.approx(4.0)
    assert ring.area() == pytest.approx(np.pi * (14 ** 2 - 10 ** 2))
    assert wi.annulus((0, 0), 0.0, 5.0).width() == pytest.approx(10.0)  # a disk
    quarter = ring.sector(0.0, np.pi / 2)
    assert quarter.area() == pytest.approx(ring.area() / 4)
    # a point on the mid-radius near the θ = 0 edge: the radial edge is nearer than the rims
    assert quarter.distance(np.array([1.0 + 12 * np.cos(0.05)]),
                            np.array([2.0 + 12 * np.sin(0.05)]))[0] == pytest.approx(
        12 * np.sin(0.05), rel=1e-9)
    assert quarter.contains(np.array([1.0 - 12.0]), np.array([2.0]))[0] == np.False_
    assert quarter.width() == pytest.approx(4.0, rel=0.02)
    with pytest.raises(ValueError, match="r_in < r_out"):
        wi.annulus((0, 0), 5.0, 5.0)


def test_polygon_distance_is_signed_and_the_width_is_the_inscribed_diameter():
    rect = wi.rectangle(0.0, 0.0, 10.0, 4.0)
    np.testing.assert_allclose(rect.distance(np.array([5.0, -1.0, 5.0, 12.0]),
                                             np.array([2.0, 2.0, 3.5, 7.0])),
                               [2.0, -1.0, 0.5, -np.hypot(2, 3)])
    assert rect.width() == pytest.approx(4.0, rel=0.01)
    assert rect.area() == pytest.approx(40.0)
    ell = wi.polygon([(0, 0), (6, 0), (6, 2), (2, 2), (2, 6), (0, 6)])  # concave
    assert ell.contains(np.array([1.0, 4.0]), np.array([4.0, 4.0])).tolist() == [True, False]
    assert ell.area() == pytest.approx(20.0)
    with pytest.raises(ValueError, match="at least 3"):
        wi.polygon([(0, 0), (1, 1)])


def test_fit_region_finds_a_ring_and_otherwise_the_grains_outline():
    x, y = _ring_lattice(20, 34)
    ring = wi.fit_region(x, y, np.full(len(x), 0.45))
    assert ring.kind == "annulus"
    assert ring.centre == pytest.approx((100.0, 200.0), abs=0.05)
    # walls one grain radius beyond the innermost and outermost centres
    assert ring.r_in == pytest.approx(20.0, abs=0.4) and ring.r_out == pytest.approx(34.0,
                                                                                      abs=0.4)
    half = _ring_lattice(0, 0, keep=lambda x, y, rho: (rho > 20) & (rho < 34) & (x < 0))
    disk = _ring_lattice(0, 0, keep=lambda x, y, rho: rho < 30)
    for xs, ys in (half, disk):
        region = wi.fit_region(xs, ys, np.full(len(xs), 0.45))
        assert region.kind == "mask"
        inside = region.contains(xs, ys)
        assert inside.all()
        # the outline hugs the grains: ~0.5 beyond the outer centres, not a bounding box
        assert region.area() == pytest.approx(len(xs), rel=0.12)
    outline = wi.fit_region(*disk, np.full(len(disk[0]), 0.45))
    # the largest inscribed circle touches the rims of the grains at (±29, 0), (0, ±29)
    assert outline.width() == pytest.approx(2 * 29.45, abs=0.5)
    assert not outline.contains(np.array([100.0 + 30.5]), np.array([200.0]))[0]
    with pytest.raises(ValueError, match="no annulus"):
        wi.fit_region(*disk[:2], np.full(len(disk[0]), 0.45), kind="annulus")


def test_taper_rises_from_the_boundary_and_trusted_q_uses_the_narrowest_extent():
    ring = wi.annulus((0.0, 0.0), 10.0, 20.0)
    x = np.array([5.0, 10.0, 11.0, 12.0, 15.0, 20.5])
    w = wi.taper(ring, x, np.zeros_like(x), width=2.0)
    np.testing.assert_allclose(w, [0.0, 0.0, np.sin(np.pi / 4) ** 2, 1.0, 1.0, 0.0],
                               atol=1e-12)
    assert wi.trusted_q(ring) == pytest.approx(2 * np.pi / 10.0)
    with pytest.raises(ValueError, match="width must be > 0"):
        wi.taper(ring, x, x, width=0.0)


@pytest.mark.parametrize("spec, kind, check", [
    ("auto", "auto", None),
    ("annulus:10,20,3,5", "annulus", lambda r: (r.centre, r.r_in) == ((20.0, 40.0), 6.0)),
    ("disk:1,1,2", "disk", lambda r: r.r_in == 0 and r.r_out == 4.0),
    ("rect:0,0,4,2", "rect", lambda r: r.area() == pytest.approx(32.0)),
    ("polygon:0,0,4,0,0,4", "polygon", lambda r: r.area() == pytest.approx(32.0)),
])
def test_region_specs_scale_their_numbers(spec, kind, check):
    region, got = wi.parse_region(spec, scale=2.0)
    assert got == kind
    assert (region is None) == (check is None)
    if check:
        assert check(region)


@pytest.mark.parametrize("spec", ["ring", "annulus:1,2,3", "polygon:0,0,1,1", "rect:a,b,c,d"])
def test_bad_region_specs_are_one_line_errors(spec):
    with pytest.raises(ValueError, match="region:") as err:
        wi.parse_region(spec)
    assert "\n" not in str(err.value)
