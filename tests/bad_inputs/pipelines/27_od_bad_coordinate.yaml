# expect: 6:17: sources[0].pairs[0].from: invalid coordinate (lat 95, lon 24.9); expected [lat, lon]
sources:
  - id: od
    type: od_pairs
    pairs:
      - {id: a, from: [95.0, 24.9], to: [60.17, 24.95]}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
valhalla: {url: "http://127.0.0.1:8002", dataset: x}
stages:
  - {id: f, type: features}
