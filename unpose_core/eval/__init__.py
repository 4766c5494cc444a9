"""Evaluation: pose and reconstruction metrics, the reference-view protocol, methods, benchmark."""
