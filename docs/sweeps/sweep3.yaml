cells:
  - {name: "B (current defaults)"}
  - {name: "B+turn0.3", avoid_turn_rad: 0.3}
  - {name: "B+turn0.3 static", avoid_turn_rad: 0.3, avoid_turn_static: true}
  - {name: "B+cap taper0", ref_turn_cap: true, ref_taper_m: 0.0}
  - {name: "B+cap taper0 turn0.3 static", ref_turn_cap: true, ref_taper_m: 0.0, avoid_turn_rad: 0.3, avoid_turn_static: true}
  - {name: "B+cap turn0.3", ref_turn_cap: true, avoid_turn_rad: 0.3}
