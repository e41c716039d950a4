cells:
  - {name: "B+turn0.3 align60", avoid_turn_rad: 0.3, ref_align_speed: true, ref_align_free_rad: 1.047}
  - {name: "B+turn0.3 align60 cap", avoid_turn_rad: 0.3, ref_align_speed: true, ref_align_free_rad: 1.047, ref_turn_cap: true}
  - {name: "B+turn0.3 static align60", avoid_turn_rad: 0.3, avoid_turn_static: true, ref_align_speed: true, ref_align_free_rad: 1.047}
  - {name: "B+cap turn0.3", ref_turn_cap: true, avoid_turn_rad: 0.3}
