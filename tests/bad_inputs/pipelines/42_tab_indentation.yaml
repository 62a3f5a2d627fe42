# expect: 3:1: YAML syntax error: found character that cannot start any token
sources:
	- {id: c, type: drive_cycle, path: x.csv}
