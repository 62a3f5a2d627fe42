# expect: 15:9: stages[2].k1: gains must satisfy 0 < k1 < k2 < k3, found 5, 3, 12
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
valhalla: {url: "http://127.0.0.1:8002", dataset: x}
stages:
  - {id: f, type: features}
  - {id: ref, type: reference, after: [f]}
  - id: pid
    type: pid
    after: [ref]
    k2: 3
    k3: 12
    k1: 5
