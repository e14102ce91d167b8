# Cases of the anisotropy dataset (session 4): the same substrate and impact speed with two
# footprint anisotropies, so that the silhouette alone cannot tell them apart.
#   default: aspect from the contact angles (1.10 at rest, 1.16 while spreading)
#   pinned:  aspect_eq 1.4 / aspect_spread 1.5, drops pinned on the ridges (1.2-2 is reported
#            for grooved surfaces)
# Build with:  labkit synth dataset runs/ds_pinned --cases experiments/configs/cases_pinned.yaml
- {case: flat, U0_m_s: 0.7}
- {case: flat, U0_m_s: 0.5}
- {case: PLA, U0_m_s: 0.7}
- {case: PLA, U0_m_s: 0.7, aspect_eq: 1.4, aspect_spread: 1.5}
- {case: PDMS, U0_m_s: 0.7}
- {case: PDMS, U0_m_s: 0.7, aspect_eq: 1.4, aspect_spread: 1.5}
