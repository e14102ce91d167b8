# Per-substrate orientation campaign: grooved PLA and PDMS at alpha = 0, 45, 90 deg, 2 x 3 drops each.
name: orientation campaign
steps:
  - prime: {volume_ul: 5, rate_ul_s: 5}
  - campaign:
      substrates: [PLA, PDMS]
      alphas_deg: [0, 45, 90]
      repetitions: 2
      drops: 3
