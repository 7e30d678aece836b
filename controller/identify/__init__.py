"""System identification from recordings: the steering actuator, the car, the pose's latency and
the residual box W.

* :mod:`controller.identify.actuator`: ``python -m controller identify-actuator``, the dead time
  and lag of the steering actuator from SteeringCommand against SteeringStatus frames;
* :mod:`controller.identify.vehicle`: ``python -m controller identify-vehicle``, the cornering
  stiffnesses and yaw inertia of the single-track model from VehicleDynamics and SteeringStatus
  frames;
* :mod:`controller.identify.pose_latency`: ``python -m controller identify-pose-latency``, the
  localisation's latency from PoseHeading against VehicleDynamics frames;
* :mod:`controller.identify.residuals`: ``python -m controller identify-w``, the box W of the
  one-step prediction residual of the tubesteer model (:mod:`controller.law.lookahead_model`);
* :mod:`controller.identify.recording`: what they read from a recording.

See docs/identification.md.
"""
