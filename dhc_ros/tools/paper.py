"""Published figures to print beside measured ones (DHC paper, ICRA 2021; see DHC_SPEC.md)."""

from sim_world.world import STEP_LIMIT

# Average steps on random maps of density 0.3, keyed by map side then agent count.
PAPER_DHC_AVG_STEPS = {
    40: {4: 52.33, 8: 63.90, 16: 79.63, 32: 100.10, 64: 147.26},
    80: {4: 96.72, 8: 109.24, 16: 122.54, 32: 138.32, 64: 163.50},
}
PAPER_ODRM_AVG_STEPS = {
    40: {4: 50.00, 8: 52.17, 16: 59.78, 32: 67.39, 64: 82.60},
    80: {4: 93.40, 8: 104.92, 16: 114.75, 32: 121.31, 64: 134.42},
}
# The paper's step limits: 256 on 40x40, 386 on 80x80.
PAPER_STEP_LIMIT = {40: STEP_LIMIT, 80: 386}


def paper_dhc(map_side: int, agents: int) -> float | None:
    return PAPER_DHC_AVG_STEPS.get(map_side, {}).get(agents)
