name: broken vehicle (a fixture for 22_vehicle_file_error.yaml)
mass_kg: 1500
drag_coefficient: 0.3
frontal_area_m2: 2.3
rolling: {cr: 1.75, c1: 0.0328, c2: 4.575, c1_speed_unit: mph}
air_density_kg_m3: 1.2256
gravity_mps2: 9.8066
eta_driveline: 0.92
eta_motor: 0.91
eta_battery: 0.90
regen_alpha_mps2: 0.0411
aux_power_w: 700
battery_capacity_wh: 24000
