"""Bench simulator: the electro-hydraulic cylinder, servovalve and sensors of the paper's test bench."""
