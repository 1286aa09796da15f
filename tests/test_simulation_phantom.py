import numpy as np

from smarttrack.forward.forecast import direct_signal
from smarttrack.protocol.messages import CORONAL
from smarttrack.simulation.phantom import Background, CoilModel, Ellipsoid, FieldModel, Phantom, slab_factor
from smarttrack.simulation.sequence import small_header
from smarttrack.simulation.stream import background_lines


def test_background_lines_match_a_brute_force_sum_over_a_fine_slab():
    """Ellipse sections, a coil plane wave, a B0 gradient and the slab against a direct sum of small voxels."""
    h = small_header()
    c, s = np.cos(0.4), np.sin(0.4)
    ell = Ellipsoid((3.0, 1.0, -2.0), (9.0, 6.0, 5.0), 1.3, 40.0, ((c, 0, s), (0, 1, 0), (-s, 0, c)))
    coils = CoilModel(np.array([[1.0, 0.4j]]), np.array([[0.0, 0.0, 0.0], [0.004, 0.01, 0.003]]))
    bg = Background(Phantom((ell,)), coils, FieldModel(20.0, (0.3, 0.5, 0.8)), slice_scale=1.05)
    hh = small_header(n_coils=1)
    rng = np.random.default_rng(5)
    k = rng.uniform(-0.3, 0.3, (3, 40, 2))
    t = rng.uniform(1e-3, 7e-3, (3, 40))
    kz = np.array([0.0, 2 * np.pi / 15, 2 * np.pi / 15])
    rot, trans = np.broadcast_to(np.eye(3), (3, 3, 3)), np.zeros((3, 3))
    got = background_lines(bg, hh, 0, rot, trans, k, t, kz)[:, 0]
    # Brute force: voxels of the extruded section (the section through the plane centre) over the slab.
    d = 0.15
    px = h.pixel_mm[0]
    u = np.arange(-15, 15, d) + d / 2
    uu, vv = np.meshgrid(u, u, indexing="ij")
    pts = CORONAL.to_scanner_mm(np.stack([uu.ravel(), vv.ravel()], -1))
    q = ell.quadric()
    dd = pts - np.array(ell.centre_mm)
    inside = np.einsum("ni,ij,nj->n", dd, q, dd) <= 1
    thick = 15 * 1.05
    z = np.arange(-thick / 2, thick / 2, 1.05) + 0.525
    for line in range(3):
        want = 0
        for zz in z:
            p3 = pts[inside] + zz * np.array(CORONAL.slice_dir)
            w = 1.3 * coils.at(p3)[:, 0] * d * d * 1.05 / (px * px * 15)
            f = bg.offres.at(p3)
            r = np.stack([uu.ravel()[inside], vv.ravel()[inside]], -1) / px
            want = want + direct_signal(w, r, np.full(r.shape[0], zz), f, k[line], t[line], kz[line], t2star_ms=40.0)
        err = np.linalg.norm(got[line] - want) / np.linalg.norm(want)
        assert err < 0.03, (line, err)


def test_slab_factor_dephases_nominal_slab_and_leaves_a_residual_for_a_thicker_one():
    assert abs(slab_factor(2 * np.pi / 15, 15.0, 1.0)) < 1e-12
    assert 0.02 < abs(slab_factor(2 * np.pi / 15, 15.0, 1.05)) < 0.1
    assert slab_factor(0.0, 15.0, 1.05) == 1.05
