"""A SITL-free simulated drone: scripted flight, rendered video, MAVLink autopilot side."""
