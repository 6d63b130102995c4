"""Planner service: the Muelling & Peters (2009) model.

Pure cores (no Zenoh, no threads, no clock reads; time is an argument):

- ``ball_model``: ball flight (gravity, drag, optional Magnus) and table bounce, predictions;
- ``goal_solver``: desired outgoing ball velocity, racket normal and racket velocity;
- ``estimator``: ball state estimator (EKF on stamped 3-D positions) with resets and gating.
"""
