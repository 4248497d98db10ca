"""The simulated robot with a CANopen CiA 402 drive per wheel (rhc-hil firmware --profile cia402)."""
