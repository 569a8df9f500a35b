//! The machine a run or a benchmark ran on, in its log and its JSON: speed ratios differ a lot
//! between the 2-core VMs this project runs on (Zen 2, Zen 3, AVX-512 Xeons), and "AMD EPYC",
//! all `lscpu` names some of them, does not tell Zen 2 from Zen 3; the family and model do.

/// e.g. `AMD EPYC (family 25 model 1), avx2, 2 cores`; `unknown` parts where `/proc/cpuinfo`
/// is missing (not Linux) or lacks a field.
pub fn describe() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    describe_from(&info, std::thread::available_parallelism().map_or(0, usize::from))
}

fn describe_from(cpuinfo: &str, cores: usize) -> String {
    // Every processor repeats the same fields; the first one's are enough on these VMs.
    let field = |name: &str| {
        cpuinfo.lines().find_map(|l| l.split_once(':').filter(|(k, _)| k.trim() == name).map(|(_, v)| v.trim().to_string()))
    };
    let name = field("model name").unwrap_or_else(|| "unknown CPU".into());
    let family = field("cpu family").unwrap_or_else(|| "?".into());
    let model = field("model").unwrap_or_else(|| "?".into());
    let flags = field("flags").unwrap_or_default();
    let widest = if flags.split_whitespace().any(|f| f == "avx512f") {
        "avx512f"
    } else if flags.split_whitespace().any(|f| f == "avx2") {
        "avx2"
    } else {
        "no avx2"
    };
    format!("{name} (family {family} model {model}), {widest}, {cores} cores")
}

#[cfg(test)]
mod tests {
    use super::describe_from;

    #[test]
    fn names_family_model_and_widest_vectors() {
        let info = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse2 avx2 fma\n\nprocessor\t: 1\nmodel name\t: AMD EPYC\n";
        assert_eq!(describe_from(info, 2), "AMD EPYC (family 25 model 1), avx2, 2 cores");
        let xeon = "cpu family\t: 6\nmodel\t\t: 106\nmodel name\t: Intel(R) Xeon(R)\nflags\t\t: avx2 avx512f\n";
        assert_eq!(describe_from(xeon, 2), "Intel(R) Xeon(R) (family 6 model 106), avx512f, 2 cores");
        assert_eq!(describe_from("", 1), "unknown CPU (family ? model ?), no avx2, 1 cores");
    }
}
