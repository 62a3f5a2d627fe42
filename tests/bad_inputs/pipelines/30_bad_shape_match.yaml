# expect: 10:18: stages[0].shape_match: unknown variant `snap`, expected one of `map_snap`, `edge_walk`, `walk_or_snap`
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
valhalla: {url: "http://127.0.0.1:8002", dataset: x}
stages:
  - id: f
    type: features
    shape_match: snap
