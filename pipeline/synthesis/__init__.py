"""Grasp synthesis: contact candidates, the DFC-family energy, the optimiser, (hand, object) pair runs."""
