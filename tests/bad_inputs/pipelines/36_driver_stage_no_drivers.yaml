# expect: 3:1: (document): stage `driver2` (type driver) needs `drivers:`, each with a `model:`
# expect: 12:46: stages[3].window: unknown field `window`, expected one of `cutoff_per_m`, `batch_size`, `runtime`, `v_floor_mps`, `standstill_radius_m
valhalla: {url: "http://127.0.0.1:9", dataset: x}
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: features, type: features}
  - {id: reference, type: reference, after: [features]}
  - {id: pid, type: pid, after: [reference]}
  - {id: driver, type: driver, after: [pid], window: 10}
  - {id: driver2, type: driver, after: [pid]}
