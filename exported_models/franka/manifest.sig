{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "b3d03a464b12e34e26cd52d102d414341e1d996c27be3218c38ac9f76908dcf7",
  "key_id": "ff91e6ed2f0be265",
  "signature": "u0deYUKrxAynUYNdvTbFyL8b6B0IXfHNiVPaQUanZTPKOVBHcdmKM9vjvVSHjhnC9AzPKfVLkPapMVmmbksXCw=="
}
