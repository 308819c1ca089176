"""Scoring: the thesis's protocol (3D boxes projected back to 2D test images, 11-point AP) and true 3D metrics."""
