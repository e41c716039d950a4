base: {}
cells:
  - {name: "current defaults (B)"}
  - {name: "B+turn0.3", avoid_turn_rad: 0.3}
  - {name: "B+turn0.3 static", avoid_turn_rad: 0.3, avoid_turn_static: true}
  - {name: "B+cap taper0", ref_turn_cap: true, ref_taper_m: 0.0}
  - {name: "B+cap taper0 turn0.3 static", ref_turn_cap: true, ref_taper_m: 0.0, avoid_turn_rad: 0.3, avoid_turn_static: true}
  - {name: "B+cap taper0.5 turn0.3 static", ref_turn_cap: true, ref_taper_m: 0.5, avoid_turn_rad: 0.3, avoid_turn_static: true}
  - {name: "B+cap taper0 turn0.3 static floor0.2", ref_turn_cap: true, ref_taper_m: 0.0, avoid_turn_rad: 0.3, avoid_turn_static: true, lin_speed_floor_mps: 0.2}
  - {name: "B+cap taper0 turn0.3 static prevplan", ref_turn_cap: true, ref_taper_m: 0.0, avoid_turn_rad: 0.3, avoid_turn_static: true, nominal: previous_plan}
