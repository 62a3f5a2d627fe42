# expect: 7:5: sources[0].bbox: expected [min_lat, min_lon, max_lat, max_lon] with min < max
sources:
  - id: gen
    type: od_generate
    n: 10
    seed: 1
    bbox: [60.18, 24.93, 60.16, 24.95]
    min_km: 0.5
    max_km: 2
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
valhalla: {url: "http://127.0.0.1:8002", dataset: x}
stages:
  - {id: f, type: features}
