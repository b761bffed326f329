"""Measuring dances: the metrics (beats, BAS, Frechet distances, kinetic features, motion
statistics), the paper's Table 1 and its report, its baselines, the independent style judge,
the judge against real dancers, whole-body motion reports, charts, and the ballroom set's
music alignment. Stands only on ``train.data``."""
