# Nissan Leaf 2016 (24 kWh, calibrated to EPA UDDS + HWFET): written by `bev-batch calibrate data/calibration/leaf_epa.yaml`.
# Base: preset:nissan_leaf_2016. Least squares (Levenberg–Marquardt) over the VT-CPEM energy stage;
# converged (step below tolerance) after 7 iterations; prior_weight 0.03.
# Parameters, before → after:
#   aux_power_w        700 → 363.653 W
#   rolling_cr         1.75 → 1.2835
#   eta_battery        0.9 → 0.929108
# Wh/km (battery side): target / before / after:
#   udds         115.6 / 147.4 / 115.9
#   hwfet        135.2 / 162.3 / 134.9
#   us06         - / 228.4 / 196.6 (held out)
# Residual RMS (relative): 24.09 % → 0.26 %.
name: Nissan Leaf 2016 (24 kWh, calibrated to EPA UDDS + HWFET)
sources:
- Fiori, Ahn, Rakha (2016), Applied Energy 168:257-268, Table 2
- Rakha et al. (2001), J. Transp. Eng. 127(5) — Cr, c1, c2
- 'Calibrated from preset:nissan_leaf_2016 by `bev-batch calibrate data/calibration/leaf_epa.yaml` (free: aux_power_w, rolling_cr, eta_battery; prior_weight 0.03)'
- 'fit target udds (data/cycles/udds.csv): 115.60 Wh/km battery side (= 136 Wh/km at the wall × charge_efficiency 0.850); fitted 115.94; residual +0.29 % — EPA dyno, 2016 Nissan Leaf 24 kWh, UDDS, raw (unadjusted) wall energy ~136 Wh/km'
- 'fit target hwfet (data/cycles/hwfet.csv): 135.15 Wh/km battery side (= 159 Wh/km at the wall × charge_efficiency 0.850); fitted 134.85; residual -0.22 % — EPA dyno, 2016 Nissan Leaf 24 kWh, HWFET, raw (unadjusted) wall energy ~159 Wh/km'
mass_kg: 1521.0
drag_coefficient: 0.28
frontal_area_m2: 2.3316
rolling:
  cr: 1.2835
  c1: 0.0328
  c2: 4.575
  c1_speed_unit: kph
air_density_kg_m3: 1.2256
gravity_mps2: 9.8066
eta_driveline: 0.92
eta_motor: 0.91
eta_battery: 0.929108
regen_alpha_mps2: 0.0411
regen_eta_max: 1.0
aux_power_w: 363.653
battery_capacity_wh: 24000.0
