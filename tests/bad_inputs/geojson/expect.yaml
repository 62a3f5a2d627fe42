# GeoJSON routes, all in ONE run beside a good route: each bad file (or
# feature) fails alone with these fragments in its aggregates `error`, the
# good route is computed. A file whose features are routes of their own
# maps route ids to fragments (`ok` = must succeed).
01_truncated.geojson: ["01_truncated.geojson:5: column 9: invalid JSON: EOF while parsing an object"]
02_empty.geojson: ["02_empty.geojson: the file is empty; expected GeoJSON"]
03_no_type.geojson: ["03_no_type.geojson: $.type: expected a GeoJSON type"]
04_point_only.geojson: ["04_point_only.geojson: no LineString or MultiLineString geometry found"]
05_one_point.geojson: ["05_one_point.geojson: $.features[0].geometry.coordinates: a route needs at least 2 positions, found 1"]
06_zero_length.geojson: ["06_zero_length.geojson: $.features[0].geometry.coordinates: the line is 0.00 m long (zero-length route)"]
07_latitude_95.geojson: ["07_latitude_95.geojson: $.features[0].geometry.coordinates[0]: invalid coordinate (lat 95, lon 24.943999)"]
08_longitude_200.geojson: ["08_longitude_200.geojson: $.features[0].geometry.coordinates[0]: invalid coordinate (lat 60.1655, lon 200)"]
09_lat_lon_swapped.geojson: ["Valhalla trace_attributes: HTTP 400", "is the route inside the map data", "positions are [lon, lat]; the first point read is lat 24.943999, lon 60.165500"]
10_off_the_map_paris.geojson: ["Valhalla trace_attributes: HTTP 400", "is the route inside the map data", "lat 48.858400, lon 2.294500"]
11_number_out_of_range.geojson: ["11_number_out_of_range.geojson:1: column 52: invalid JSON: number out of range"]
12_string_coordinates.geojson: ["12_string_coordinates.geojson: $.coordinates[0]: expected [lon, lat], found [\"24.94\",\"60.16\"]"]
13_nested_too_deep.geojson: ["13_nested_too_deep.geojson:1: column 128: invalid JSON: recursion limit exceeded"]
14_empty_collection.geojson: ["14_empty_collection.geojson: no LineString or MultiLineString geometry found"]
15_null_geometry.geojson: ["15_null_geometry.geojson: $.geometry: missing"]
16_nan_literal.geojson: ["16_nan_literal.geojson:1: column 41: invalid JSON: expected value"]
17_polygon.geojson: ["17_polygon.geojson: no LineString or MultiLineString geometry found"]
18_coordinates_not_array.geojson: ["18_coordinates_not_array.geojson: $.coordinates: expected an array of [lon, lat] positions"]
19_one_coordinate_value.geojson: ["19_one_coordinate_value.geojson: $.coordinates[0]: expected [lon, lat], found [24.94]"]
20_multilinestring_empty_part.geojson: ["20_multilinestring_empty_part.geojson: $.coordinates: a route needs at least 2 positions, found 0"]
21_features_not_array.geojson: ["21_features_not_array.geojson: $.features: expected an array"]
22_unknown_type.geojson: ["22_unknown_type.geojson: $.type: unsupported GeoJSON type `Linestring`; expected FeatureCollection, Feature, LineString or MultiLineString (case matters)"]
23_jump_across_the_world.geojson: ["Valhalla trace_attributes: HTTP 400, error 154: Path distance exceeds the max distance limit"]
24_not_utf8.geojson: ["24_not_utf8.geojson: cannot read: stream did not contain valid UTF-8"]
25_collection_one_bad_feature.geojson:
  mixed_good_a: ok
  mixed_bad_b: ["25_collection_one_bad_feature.geojson: $.features[1].geometry.coordinates: a route needs at least 2 positions, found 1"]
  mixed_good_c: ok
26_reversed_against_one_way.geojson: ["inconsistent response: edge 35 starts at shape point", "the matched path is discontinuous"]
