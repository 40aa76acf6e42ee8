"""Control mathematics (no ROS, no simulator): plant model (8)-(12), H-infinity synthesis (14)-(15),
coprime factorisations and Q (2)-(5), (17)-(18), margins, the design artefact, the detector
(6)-(7) and the once-per-sample steppers."""
