# Seed 001's static semantic library: the 20 indoor classes a place may be described by (REFERENCE.md),
# the dynamic classes it names (people, animals, handbag, teddy bear) and a confidence threshold.
# `aliases` maps detector class names (PASCAL VOC's tvmonitor, COCO's dining table...) to the library's.
_target_: vloc_runtime.semantic_library.SemanticLibrary
name: indoor20
static: [chair, table, desk, sofa, bed, lamp, trashcan, side table, door, bookshelf, keyboard, computer,
         computer monitor, fridge, printer, tv, clock, bench, telephone, window]
dynamic: [person, cat, dog, bird, handbag, teddy bear]
confidence_threshold: 0.5
aliases: {tvmonitor: tv, dining table: table, couch: sofa, refrigerator: fridge, cell phone: telephone, laptop: computer}
