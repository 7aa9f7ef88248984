"""Spring models f = grad P (eq. 4) against hand-derived values."""
import numpy as np
import pytest

from plant.contact import contact_force, contact_potential, deflection_for_force


def test_linear_spring_hand_values():
    z = np.array([1e-3, -2e-3, 0.5e-3])
    np.testing.assert_array_equal(contact_force("linear", 2.5e4, z), [25.0, -50.0, 12.5])
    # P = k/2 |z|^2 = 1.25e4 * (1 + 4 + 0.25) e-6
    assert contact_potential("linear", 2.5e4, z) == pytest.approx(1.25e4 * 5.25e-6, rel=1e-14)


def test_quartic_spring_hand_values():
    # P = b |z|^4, f = 4 b |z|^2 z. z = (3, 4, 0) mm: |z|^2 = 25e-6
    b = 1e8
    z = np.array([3e-3, 4e-3, 0.0])
    f = contact_force("quartic", b, z)
    np.testing.assert_allclose(f, 4 * b * 25e-6 * z, rtol=1e-14)
    np.testing.assert_allclose(f, [30.0, 40.0, 0.0], rtol=1e-12)
    assert contact_potential("quartic", b, z) == pytest.approx(b * 625e-12, rel=1e-12)


@pytest.mark.parametrize("model,k", [("linear", 2.5e4), ("quartic", 3e9)])
def test_force_is_gradient_of_potential(model, k):
    rng = np.random.default_rng(1)
    for _ in range(5):
        z = rng.normal(scale=1e-3, size=3)
        grad = np.zeros(3)
        for j in range(3):
            dz = np.zeros(3)
            dz[j] = 1e-8
            grad[j] = (contact_potential(model, k, z + dz) - contact_potential(model, k, z - dz)) / 2e-8
        np.testing.assert_allclose(contact_force(model, k, z), grad, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("model,k", [("linear", 2.5e4), ("quartic", 3e9)])
def test_deflection_inverts_force(model, k):
    f = np.array([1.0, -7.0, 7.3575])
    np.testing.assert_allclose(contact_force(model, k, deflection_for_force(model, k, f)), f, rtol=1e-12)
    np.testing.assert_array_equal(deflection_for_force(model, k, np.zeros(3)), np.zeros(3))
