{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "de61d7b1d1b2e84036d6a2d70fb869798aa14b8292dbdb5926951e99bd0de055",
  "key_id": "2a765bda3671f2a9",
  "signature": "g8+8rlBh3SVx6vPyYWF7F2OqOGz8LvK5vLTiiLs+IHE3liaJDCcPWJxJT9sQAOJoXTpPKq/wHfkyg3Lq9vC1Aw=="
}
