"""The pure control law (model, tube, MPC, preview, limiter, estimator): no bus."""
