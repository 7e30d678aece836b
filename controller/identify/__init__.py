"""System identification from recordings: the steering actuator and the residual box W.

* :mod:`controller.identify.actuator`: ``python -m controller identify-actuator``, the dead time
  and lag of the steering actuator from SteeringCommand against SteeringStatus frames;
* :mod:`controller.identify.residuals`: ``python -m controller identify-w``, the box W of the
  one-step prediction residual of the tubesteer model (:mod:`controller.law.lookahead_model`);
* :mod:`controller.identify.recording`: what both read from a recording.

See docs/identification.md.
"""
