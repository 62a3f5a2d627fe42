name: Nissan Leaf 2016 (24 kWh)
sources:
  - "Fiori, Ahn, Rakha (2016), Applied Energy 168:257-268, Table 2"
  - "Rakha et al. (2001), J. Transp. Eng. 127(5) — Cr, c1, c2"
mass_kg: -1521
drag_coefficient: 0.28
frontal_area_m2: 2.3316
rolling:
  cr: 1.75
  c1: 0.0328
  c2: 4.575
  # Rakha's road-load form is Cr/1000 * (c1*v + c2) with v in km/h.
  c1_speed_unit: kph
air_density_kg_m3: 1.2256
gravity_mps2: 9.8066
eta_driveline: 0.92
eta_motor: 0.91
eta_battery: 0.90
regen_alpha_mps2: 0.0411
regen_eta_max: 1.0
aux_power_w: 700
battery_capacity_wh: 24000
