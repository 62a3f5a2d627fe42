# expect: 1:1: (document): expected a mapping
# (nothing but comments)
