# expect: 12:9: stages[2].k1: invalid type: string "fast", expected f64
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
    k1: fast
    after: [ref]
