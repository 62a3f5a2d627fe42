# expect: 6:83: sources[0].pairs[0].departure: expected a local date and time like `2026-01-15T08:30`, found `tomorrow 8am`
valhalla: {url: "http://127.0.0.1:9", dataset: x}
sources:
  - id: trips
    type: od_pairs
    pairs: [{id: t1, from: [60.1699, 24.9384], to: [60.1756, 24.9250], departure: tomorrow 8am}]
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: features, type: features}
