"""Channel model against docs/model.md's hand-computed sanity values."""

import math

import numpy as np
import pytest

from services.channel import model as cm
from services.settings import ChannelSettings
from services.types import Obstacle, Pose
from tests import helpers

CH = ChannelSettings()


@pytest.mark.parametrize("d, los, cnr", [(5.0, True, 67.5), (5.0, False, 19.7), (7.0, False, 11.3)])
def test_cnr_without_fading(d, los, cnr):
    assert cm.cnr_dB(cm.path_gain_dB(d, los, CH), 0.0, CH) == pytest.approx(cnr, abs=0.05)


def test_path_gain_is_negative_and_clamped():
    assert cm.path_gain_dB(5.0, True, CH) == pytest.approx(-25 * math.log10(5.0))
    assert cm.path_gain_dB(0.0, True, CH) == cm.path_gain_dB(0.1, True, CH)


@pytest.mark.parametrize("los, rate_max", [(True, 1940.0), (False, 365.0)])
def test_max_rate_at_1W(los, rate_max):
    cnr = cm.cnr_dB(cm.path_gain_dB(5.0, los, CH), 0.0, CH)
    assert cm.max_rate_for_power_Mbps(cnr, 1.0, CH) == pytest.approx(rate_max, rel=0.01)


@pytest.mark.parametrize("d, los, power", [(5.0, True, 4.5e-5), (5.0, False, 2.7), (7.0, False, 19.0)])
def test_power_for_500_Mbps(d, los, power):
    cnr = cm.cnr_dB(cm.path_gain_dB(d, los, CH), 0.0, CH)
    assert cm.required_power_W(500.0, cnr, CH) == pytest.approx(power, rel=0.03)


def test_power_and_max_rate_are_inverse():
    for cnr in (5.0, 20.0, 60.0):
        r = cm.max_rate_for_power_Mbps(cnr, 0.3, CH)
        assert cm.required_power_W(r, cnr, CH) == pytest.approx(0.3, rel=1e-9)
    assert cm.required_power_W(0.0, 10.0, CH) == 0.0


def test_los_geometry():
    bs = (0.0, 0.0)
    ob = lambda x, y, r=0.25: Obstacle(0, x, y, 0.0, 0.0, r)
    assert cm.line_of_sight(4.0, 4.0, bs, [])
    assert not cm.line_of_sight(4.0, 4.0, bs, [ob(2.0, 2.0)])          # on the segment
    assert not cm.line_of_sight(4.0, 4.0, bs, [ob(2.1, 1.9)])          # 0.14 m off it
    assert cm.line_of_sight(4.0, 4.0, bs, [ob(2.3, 1.7)])              # 0.42 m off it
    assert cm.line_of_sight(4.0, 4.0, bs, [ob(5.0, 5.0)])              # behind the robot
    assert cm.line_of_sight(4.0, 4.0, bs, [ob(-1.0, -1.0)])            # behind the base station
    assert not cm.line_of_sight(4.0, 4.0, bs, [ob(4.2, 4.2, 0.3)])     # disc covers the robot


def test_rician_fading_has_unit_mean_and_K_sets_spread():
    rng = np.random.default_rng(0)
    n = 200_000
    ph, re, im = rng.random(n), rng.standard_normal(n), rng.standard_normal(n)
    for K_dB in (12.0, 7.0):
        g = np.array([cm.rician_power_gain(K_dB, a, b, c) for a, b, c in zip(ph[:20000], re, im)])
        assert g.mean() == pytest.approx(1.0, abs=0.02)
    g12 = np.array([cm.rician_power_gain(12.0, a, b, c) for a, b, c in zip(ph[:5000], re, im)])
    g7 = np.array([cm.rician_power_gain(7.0, a, b, c) for a, b, c in zip(ph[:5000], re, im)])
    assert g7.std() > g12.std()


def _scenario(policy="report", seed=1, psi=500.0):
    return helpers.scenario((5, 5, 0), (6, 6), seed=seed, buffer={"psi_Mbps": psi},
                            channel={"power_policy": policy})


def test_fading_is_keyed_by_seed_and_step():
    a, b = cm.ChannelModel(_scenario(seed=1)), cm.ChannelModel(_scenario(seed=2))
    assert a.fading_dB(3, True) == cm.ChannelModel(_scenario(seed=1)).fading_dB(3, True)
    assert a.fading_dB(3, True) != a.fading_dB(4, True)
    assert a.fading_dB(3, True) != b.fading_dB(3, True)


def test_transmit_report_counts_violation_and_clip_obeys_pmax():
    link = cm.Link(los=False, distance_m=7.0, path_gain_dB=cm.path_gain_dB(7.0, False, CH),
                   fading_dB=0.0, cnr_dB=11.32)
    report = cm.ChannelModel(_scenario("report")).transmit(link, 500.0, buffer_Mb=400.0)
    assert report.rate_sent_Mbps == 500.0
    assert report.tx_power_W == pytest.approx(19.0, rel=0.03) and report.power_violation
    clip = cm.ChannelModel(_scenario("clip")).transmit(link, 500.0, buffer_Mb=400.0)
    assert clip.rate_sent_Mbps == pytest.approx(141.5, rel=0.01)
    assert clip.tx_power_W == pytest.approx(1.0) and not clip.power_violation


def test_transmit_cannot_send_more_than_the_buffer_holds():
    link = cm.Link(los=True, distance_m=5.0, path_gain_dB=-17.5, fading_dB=0.0, cnr_dB=67.5)
    tx = cm.ChannelModel(_scenario(psi=500.0)).transmit(link, 1200.0, buffer_Mb=10.0)
    # (L + psi dt) / dt = (10 + 50) / 0.1
    assert tx.rate_sent_Mbps == pytest.approx(600.0)
    assert tx.rate_cmd_Mbps == 1200.0


def test_link_uses_true_geometry():
    model = cm.ChannelModel(_scenario())
    blocked = model.link(0, Pose(4.0, 4.0, 0.0), [Obstacle(0, 2.0, 2.0, 0, 0, 0.25)])
    clear = model.link(0, Pose(4.0, 4.0, 0.0), [])
    assert not blocked.los and clear.los
    assert blocked.fading_dB != clear.fading_dB  # same draws, different K
    assert blocked.cnr_dB == pytest.approx(blocked.path_gain_dB + blocked.fading_dB + 85.0)


def test_the_array_and_casadi_forms_of_the_physics_agree_with_the_scalar_one():
    """services/channel/physics.py: what the fixed-rate search, the plots and the NMPC use
    against what the channel service uses."""
    import casadi as ca

    from services.channel import physics
    rng = np.random.default_rng(7)
    d = rng.uniform(0.0, 30.0, 100)
    los = rng.uniform(size=100) < 0.5
    gains = physics.path_gain_dB_array(d, los, CH)
    assert np.allclose(gains, [cm.path_gain_dB(di, li, CH) for di, li in zip(d, los)], rtol=0, atol=1e-12)
    log10_d = ca.SX.sym("l")
    los_f = ca.Function("los", [log10_d], list(physics.cnr_dB_of_log10_distance(log10_d, CH)))
    for di in d[:10]:
        dd = max(di, CH.min_distance_m)
        los_dB, nlos_dB = (float(v) for v in los_f(math.log10(dd)))
        assert los_dB == pytest.approx(cm.cnr_dB(cm.path_gain_dB(dd, True, CH), 0.0, CH), abs=1e-9)
        assert nlos_dB == pytest.approx(cm.cnr_dB(cm.path_gain_dB(dd, False, CH), 0.0, CH), abs=1e-9)
    rate, cnr = ca.SX.sym("r"), ca.SX.sym("c")
    power = ca.Function("p", [rate, cnr], [physics.tx_power_W_expr(rate, cnr, CH)])
    rate_max = ca.Function("m", [cnr], [physics.rate_max_power_Gbps_expr(cnr, CH)])
    for r_Mbps, c_dB in zip(rng.uniform(1.0, 1200.0, 20), rng.uniform(-20.0, 60.0, 20)):
        assert float(power(r_Mbps / 1000.0, c_dB)) == pytest.approx(cm.required_power_W(r_Mbps, c_dB, CH), rel=1e-9)
        assert 1000.0 * float(rate_max(c_dB)) == pytest.approx(
            cm.max_rate_for_power_Mbps(c_dB, CH.p_max_W, CH), rel=1e-9)
    assert physics.best_path_gain_dB(5.0, CH) == max(cm.path_gain_dB(5.0, True, CH),
                                                     cm.path_gain_dB(5.0, False, CH))
