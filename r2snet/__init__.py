"""R2SNet, the robot-side proposal refiner, in one package used by both the robot agent (inference)
and the fleet's workers (adaptation): the model (``model``: BFNet + the three heads), refinement at
inference (``refine``), the prepacked CPU convolutions (``packed_conv``), targets, losses and
training loops (``training``) and per-robot adaptation (``adaptation``).

Imports flow one way: ``r2snet`` uses ``perception_common`` only; it never imports ``fleet`` or
``robot_agent``."""
