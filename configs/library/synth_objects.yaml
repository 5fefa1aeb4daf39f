# The synthetic world's object library (vloc-data generate objects; vloc_train/data/synth/object_scene.py):
# 14 static classes that stay put across visits and 4 dynamic ones that move or vanish (never part of a
# place's description). tests/test_synth_objects.py checks these lists against the generated dataset.yaml.
_target_: vloc_runtime.semantic_library.SemanticLibrary
name: synth_objects
static: [car, bench, tree, dumpster, fountain, kiosk, planter, picnic_table, bus_shelter, container, solar_panel,
         manhole, statue, water_tank]
dynamic: [person, animal, van, bicycle]
confidence_threshold: 0.5
aliases: {}
