{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "3903061068c2f92c50e76679e86ab233d6f67c21aff2d3425d06164d2703bd90",
  "key_id": "ff91e6ed2f0be265",
  "signature": "Fgtj6l3WrN/ofrZ354FvIZb2v6rk6zUQz/PHVXyjS93hoKq6U4/BFHfnVNmpXhgiX4Ug0s7E+SHjfKyIgqwMAQ=="
}
