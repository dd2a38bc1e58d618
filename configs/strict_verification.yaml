# Stricter loop acceptance for scenes with repeated structure (car parks, identical facades).
verification:
  min_fitness: 0.6
  min_structure_fitness: 0.5
  min_overlap: 0.4
  max_correction_m: 10.0
loop_closure:
  max_descriptor_distance: 0.35
