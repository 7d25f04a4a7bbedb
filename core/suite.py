"""The paper suite's names: the ten household objects and HandoverSim's five settings.

The simulator defines what each name is (sim_handover/objects.py, sim_handover/motions.py); the
names alone are what a dashboard, a study or a results table needs.
"""

HOUSEHOLD_OBJECTS: tuple[str, ...] = (
    "medicine_box", "newspaper", "plate", "mug", "remote", "toothpaste", "scissors", "towel", "pen", "spoon")
SETTINGS: tuple[str, ...] = ("left", "middle", "right", "left_to_right", "right_to_left")
MOVING_SETTINGS: tuple[str, ...] = ("left_to_right", "right_to_left")
