{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "9a878e449d862e4ec2cbbf20799cd2251cf6f2abd6b16265d4a24584b3ad107a",
  "key_id": "8ab435ed14df16e0",
  "signature": "9WYCrNRaxM1t7mnGM1rLw/u0svv58ziD+3pDCnDZQJDSLNgi8B007mddvorUiCeCe1Gae8i/AgKzzjD2KZKPDw=="
}
