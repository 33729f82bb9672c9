"""Estimation techniques of the paper, all behind one contract and one run loop."""
