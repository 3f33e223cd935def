"""Textbook frame-element matrices shared by the model tests (independent of the package)."""
import numpy as np


def textbook_mass(L, m):
    """Consistent mass of the planar frame element (e.g. Przemieniecki, Cook et al.)."""
    return m * L / 420.0 * np.array([
        [140, 0, 0, 70, 0, 0],
        [0, 156, 22 * L, 0, 54, -13 * L],
        [0, 22 * L, 4 * L * L, 0, 13 * L, -3 * L * L],
        [70, 0, 0, 140, 0, 0],
        [0, 54, 13 * L, 0, 156, -22 * L],
        [0, -13 * L, -3 * L * L, 0, -22 * L, 4 * L * L],
    ])


def textbook_stiffness(L, EA, EJ):
    """Frame element stiffness (axial EA/L, Euler-Bernoulli bending EJ/L^3)."""
    a, b = EA / L, EJ / L**3
    return np.array([
        [a, 0, 0, -a, 0, 0],
        [0, 12 * b, 6 * L * b, 0, -12 * b, 6 * L * b],
        [0, 6 * L * b, 4 * L * L * b, 0, -6 * L * b, 2 * L * L * b],
        [-a, 0, 0, a, 0, 0],
        [0, -12 * b, -6 * L * b, 0, 12 * b, -6 * L * b],
        [0, 6 * L * b, 2 * L * L * b, 0, -6 * L * b, 4 * L * L * b],
    ])
