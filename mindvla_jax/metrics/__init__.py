"""Evaluation metrics: the official WOD-E2E Rater Feedback Score (:mod:`.rfs`), displacement errors per
frame and over stitched sequences (:mod:`.ade`), language and intent metrics (:mod:`.language`), the
reference planners (:mod:`.baselines`), the full report and results table (:mod:`.report`) and bird's-eye
pictures (:mod:`.bev`)."""
