"""The learned road labeller: a small convolutional net over per-sweep ground cells (``perception.road_features``)
that tells road from other ground for logs without semantic labels. Trained on labelled sweeps (simulated drives,
converted SemanticKITTI scans), versioned and promoted like the other models."""
