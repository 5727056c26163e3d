"""Features (paper Table II) and classifiers (Table III), scikit-learn style."""
