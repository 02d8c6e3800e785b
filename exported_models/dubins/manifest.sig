{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "3c911ca2d6e3772df093ee6fd51a66d578c90ea23670897b500cca053c406160",
  "key_id": "ff91e6ed2f0be265",
  "signature": "+JjPw6XFN5zgvaMU/MBFxWeuDeGXKL5MoDkNLOA9YoQRxFZgOBvyJ4Bdkr1324wSXCZYCQeWD2MLZZ7Uc9IiAg=="
}
