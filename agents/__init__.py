"""What runs on (or for) one drone: the controller, the fleet config schema, and later the
neighbour bus, the vehicle link and the runtime loop."""
