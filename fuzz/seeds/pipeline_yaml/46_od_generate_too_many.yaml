# expect: 5:8: sources[0].n: expected 1 to 1000000 pairs
sources:
  - id: g
    type: od_generate
    n: 100000000
    bbox: [60.15, 24.90, 60.20, 24.99]
    min_km: 1
    max_km: 5
vehicles:
  - {id: v, preset: nissan_leaf_2016}
valhalla: {url: "http://127.0.0.1:8002", dataset: x}
stages:
  - {id: f, type: features}
