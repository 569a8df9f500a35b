//! The targets link MuJoCo through the actor crate; bake its folder into the rpath as the
//! learner does (learner/build.rs), so they run without LD_LIBRARY_PATH.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(lib) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{lib}");
    }
}
