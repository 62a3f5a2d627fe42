# expect: 2:1: (document): expected a mapping
- sources
- stages
