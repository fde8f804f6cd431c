"""Arm controller: executes ArmCommands on an :class:`ArmController` (simulated by default, or a Universal
Robots arm through ur-rtde) and reports ArmStatus. Inputs: ``arm/command``; outputs: ``arm/status``."""
