# expect: 6:11: sources[0].type: unknown source type `cycl`
# expect: 10:13: vehicles[0].preset: unknown vehicle preset `leaf`
# expect: 13:11: stages[0].type: unknown stage type `energie`
sources:
  - id: c
    type: cycl
    path: x.csv
vehicles:
  - id: leaf
    preset: leaf
stages:
  - id: e
    type: energie
