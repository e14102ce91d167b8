# Five drops on flat SiOx with all three lights.
name: SiOx drop series
steps:
  - prompt: {message: "Fill the syringe with degassed water and mount the SiOx substrate"}
  - prime: {volume_ul: 5, rate_ul_s: 5}
  - drop_series:
      drops: 5
      substrate: SiOx
      alpha_deg: 0
      leds:
        red:   {width_us: 20}
        green: {width_us: 20}
        blue:  {width_us: 30}
