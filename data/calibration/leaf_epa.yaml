# The 2016 Nissan Leaf preset fitted to its EPA dyno energy on UDDS and HWFET;
# US06 is held out. Run: just calibrate (docs/calibration.md has the results).
#
# Targets. VT-CPEM computes battery-side energy (what the battery gives up,
# its own losses included). EPA's dyno figures are wall energy: the AC energy
# that recharges the battery after the test, so they also hold the charger's
# and the charging losses. The raw (unadjusted) dyno figures used here are
# ~136 Wh/km (UDDS) and ~159 Wh/km (HWFET) at the wall; they are given with
# `basis: wall` and multiplied by `charge_efficiency` to compare with the
# model. 0.85 (wall → stored energy) is an ASSUMPTION, not a measurement of
# this car: Level 2 charger plus charging losses are usually quoted at
# 0.80-0.90, and the targets scale linearly with it (±0.03 → ±3.5 %).
# EPA runs these tests with accessories off, so the preset's 700 W on-road
# auxiliary load (Fiori et al. 2016) is expected to fall.
#
# Free parameters: the auxiliary load (dyno vs road), the rolling constant
# C_r (Rakha's generic constants give an effective rolling coefficient of
# 0.0126 at 80 km/h, above the ~0.008-0.010 of an EV's low-rolling-resistance
# tyres) and the battery efficiency. regen_alpha_mps2 is not free: HWFET has
# almost no braking, so the two targets say little about it (trial fits that
# freed it moved it by under 6 %), and with [aux_power_w, regen_alpha_mps2,
# eta_battery] free, HWFET stays 3.6 % high with eta_battery pushed to its
# bound 1 (docs/calibration.md): the highway gap is road load, not
# regeneration. Two targets pin down two combinations of three parameters;
# the prior picks the vehicle nearest the preset.
name: Nissan Leaf 2016 (24 kWh, calibrated to EPA UDDS + HWFET)
vehicle: {preset: nissan_leaf_2016}
free: [aux_power_w, rolling_cr, eta_battery]
# A parameter moved by 30 % of its scale (its value; for η its loss 1 - η)
# costs as much as missing a target by 1 %: the targets are met well inside
# their own uncertainty, and the prior only chooses among the vehicles that meet them.
prior_weight: 0.03
charge_efficiency: 0.85
soc_start: 0.95
measurements:
  - cycle: ../cycles/udds.csv
    wh_per_km: 136
    basis: wall
    source: "EPA dyno, 2016 Nissan Leaf 24 kWh, UDDS, raw (unadjusted) wall energy ~136 Wh/km"
  - cycle: ../cycles/hwfet.csv
    wh_per_km: 159
    basis: wall
    source: "EPA dyno, 2016 Nissan Leaf 24 kWh, HWFET, raw (unadjusted) wall energy ~159 Wh/km"
check:
  # Held out: no target is fitted. For orientation FASTSim 3.1's 2016 Leaf
  # gives 175 Wh/km here (and 99.6 / 127.2 on UDDS / HWFET).
  - cycle: ../cycles/us06.csv
