{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "de61d7b1d1b2e84036d6a2d70fb869798aa14b8292dbdb5926951e99bd0de055",
  "key_id": "8ab435ed14df16e0",
  "signature": "ySt6BxOIsM9OdlPwKfl83yUW/p5IMv/Cfin80SJmayNdUd+1fRAZNu5Hy8KzgPGt06rSuSJu/B74euFTLiK0AQ=="
}
