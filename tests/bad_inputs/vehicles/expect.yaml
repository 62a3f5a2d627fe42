# Vehicle files, each referenced by a one-vehicle pipeline and validated:
# exit code 1 and every listed fragment in the error output.
01_unknown_key.yaml: ["01_unknown_key.yaml:23:16: top_speed_kph: unknown field `top_speed_kph`, expected one of"]
02_negative_mass.yaml: ["02_negative_mass.yaml:5:10: mass_kg: expected a finite number > 0, found -1521"]
03_efficiency_above_one.yaml: ["03_efficiency_above_one.yaml:17:12: eta_motor: an efficiency must be in (0, 1], found 1.3"]
04_missing_capacity.yaml: ["04_missing_capacity.yaml:1:1: (document): missing field `battery_capacity_wh`"]
05_mass_as_text.yaml: ["05_mass_as_text.yaml:5:10: mass_kg: invalid type: string \"heavy\", expected f64"]
06_nan_mass.yaml: ["06_nan_mass.yaml:5:10: mass_kg: expected a finite number > 0, found NaN"]
07_infinite_aux.yaml: ["07_infinite_aux.yaml:21:14: aux_power_w: expected a finite number ≥ 0, found inf"]
08_zero_capacity.yaml: ["08_zero_capacity.yaml:22:22: battery_capacity_wh: expected a finite number > 0, found 0"]
09_not_a_mapping.yaml: ["09_not_a_mapping.yaml:1:1: (document): this is not a mapping; expected vehicle parameters"]
10_syntax_error.yaml: ["10_syntax_error.yaml:6:17: YAML syntax error: did not find expected ',' or ']'"]
11_empty.yaml: ["11_empty.yaml:1:1: (document): the file is empty; expected vehicle parameters"]
12_absurd_mass.yaml: ["12_absurd_mass.yaml:5:10: mass_kg: 1000000000000 is above 100000 kg; check the unit"]
