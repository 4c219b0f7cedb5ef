"""Hardware-abstraction layer: one Backend interface, a MuJoCo and a CAN implementation."""
