"""Returns and advantages against a hand-written numpy reference (terminations and truncations)."""

import numpy as np
import pytest

from bac.rl import returns


def reference_returns(r, v_next, term, trunc, gamma):
    """Per-env loop: walk forward from each t, summing discounted rewards until an episode end
    or the rollout end, then bootstrap (not on termination)."""
    T, N = r.shape
    out = np.zeros((T, N))
    for n in range(N):
        for t in range(T):
            g, disc = 0.0, 1.0
            for k in range(t, T):
                g += disc * r[k, n]
                disc *= gamma
                if term[k, n]:
                    break
                if trunc[k, n] or k == T - 1:
                    g += disc * v_next[k, n]
                    break
            out[t, n] = g
    return out


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(0)
    T, N = 16, 6
    r = rng.normal(size=(T, N)).astype(np.float32)
    v = rng.normal(size=(T, N)).astype(np.float32)
    v_next = rng.normal(size=(T, N)).astype(np.float32)
    term = rng.random((T, N)) < 0.15
    trunc = (rng.random((T, N)) < 0.15) & ~term
    term[:, 0] = False  # env 0: no episode end at all
    trunc[:, 0] = False
    term[-1, 1] = True  # env 1: terminates on the last step (no bootstrap)
    trunc[-1, 2], term[-1, 2] = True, False  # env 2: truncates on the last step
    return r, v, v_next, term, trunc


def test_nstep_matches_reference(batch):
    r, _, v_next, term, trunc = batch
    got = np.asarray(returns.nstep_returns(r, v_next, term, trunc, 0.99))
    want = reference_returns(r, v_next, term, trunc, 0.99)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_no_episode_end_is_plain_discounted_sum():
    T = 5
    r = np.ones((T, 1), np.float32)
    v_next = np.full((T, 1), 10.0, np.float32)
    z = np.zeros((T, 1), bool)
    got = np.asarray(returns.nstep_returns(r, v_next, z, z, 0.5))[:, 0]
    # G_0 = 1 + .5 + .25 + .125 + .0625 + .5**5 * 10
    assert got[0] == pytest.approx(sum(0.5**k for k in range(5)) + 0.5**5 * 10)
    assert got[-1] == pytest.approx(1 + 0.5 * 10)


def test_termination_vs_truncation():
    r = np.array([[1.0], [1.0]], np.float32)
    v_next = np.array([[7.0], [3.0]], np.float32)
    term = np.array([[True], [False]])
    trunc = np.array([[False], [False]])
    g = np.asarray(returns.nstep_returns(r, v_next, term, trunc, 0.9))[:, 0]
    assert g[0] == pytest.approx(1.0)  # terminated: no bootstrap
    g = np.asarray(returns.nstep_returns(r, v_next, trunc, term, 0.9))[:, 0]
    assert g[0] == pytest.approx(1.0 + 0.9 * 7.0)  # truncated: bootstrap from V(final_obs)


def test_advantage_modes(batch):
    r, v, v_next, term, trunc = batch
    tgt, adv = returns.advantages(r, v, v_next, term, trunc, 0.99, mode="nstep")
    np.testing.assert_allclose(np.asarray(adv), reference_returns(r, v_next, term, trunc, 0.99) - v,
                               rtol=1e-5, atol=1e-5)
    tgt, adv = returns.advantages(r, v, v_next, term, trunc, 0.99, mode="td")
    want = r + 0.99 * (1 - term) * v_next
    np.testing.assert_allclose(np.asarray(tgt), want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(adv), want - v, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="agent.advantage"):
        returns.advantages(r, v, v_next, term, trunc, 0.99, mode="gae")
