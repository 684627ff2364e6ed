"""The paper's published figures, for comparison only (SPEC §7). Nothing is tuned to them."""

#: the length of the runs of Table 4 (the paper scenario's 150 s): a shorter run is not comparable
TABLE4_SECONDS = 150.0

#: Table 4, simulated ISE: case -> controller -> (theta, psi)
TABLE4 = {
    1: {"ffc": (0.004, 0.036), "lqr-paper": (0.14, 0.045)},
    2: {"ffc": (0.066, 0.039), "lqr-paper": (0.244, 0.075)},
    3: {"ffc": (0.848, 0.115), "lqr-paper": (5.319, 0.545)},
    4: {"ffc": (0.081, 0.037), "lqr-paper": (0.61, 0.089)},
    5: {"ffc": (0.887, 0.118), "lqr-paper": (6.362, 0.709)},
}

#: Table 5, experimental ISE theta + psi: case -> controller -> value
TABLE5 = {
    1: {"ffc": 0.98, "lqr-paper": 7.6},
    2: {"ffc": 2.84, "lqr-paper": 32.98},
    3: {"ffc": 3.82, "lqr-paper": 9.58},
    4: {"ffc": 1.74, "lqr-paper": 8.82},
    5: {"ffc": 3.93, "lqr-paper": 136.36},
}


def paper_ise(case: int, controller: str) -> tuple[float, float] | None:
    key = "ffc" if controller in ("ffc", "ffc-paper") else controller
    return TABLE4.get(case, {}).get(key)
